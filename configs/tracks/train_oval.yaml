# convex ellipse, flat at 1.5 m, no crossing
# Written by tools/make_tracks.py; edit the design there and re-run it.
name: train_oval
waypoints:
- [1.232, -1.957, 1.5]
- [2.485, -1.433, 1.5]
- [3.246, -0.625, 1.5]
- [3.364, 0.306, 1.5]
- [2.815, 1.177, 1.5]
- [1.709, 1.815, 1.5]
- [0.265, 2.094, 1.5]
- [-1.232, 1.957, 1.5]
- [-2.485, 1.433, 1.5]
- [-3.246, 0.625, 1.5]
- [-3.364, -0.306, 1.5]
- [-2.815, -1.177, 1.5]
- [-1.709, -1.815, 1.5]
- [-0.265, -2.094, 1.5]
gates:
- {s: 0.0, width: 1.6, height: 1.6}
- {s: 0.25, width: 1.6, height: 1.6}
- {s: 0.5, width: 1.6, height: 1.6}
- {s: 0.75, width: 1.6, height: 1.6}
track_limit: 2.0
start: {s: 0.0}
