# Racing rules (paper Table I), low-speed setting. SI units.
speed: low
overtake_margin_m: 0.75       # R2: a valid overtake needs the attacker 0.75 m ahead in track progress
collision_radius_m: 0.35      # R3: r_col; the attacker must stay at least this far from the defender
attacker_max_speed_mps: 2.0   # R6: the attacker's speed limit
defender_max_speed_mps: 1.0   # R6: the defender's limit, 1 m/s lower (paper Sec. VI-A)
speed_limit_grace_s: 1.0      # R6: after a role switch the new defender has this long to slow to its limit
laps: 5                       # R7
max_race_time_s: 200          # R7: a race not finished by then ends and is judged by time as defender
gate_window_m: 1.0            # R4: a gate is passed when crossed within this progress distance of it
