# The paper's claims (Sec. VI) as `groundstation report --claims` reads them: the first player's win rate the
# paper reports (read off Fig. 5; null where the paper states a trend but no number).
- id: C1a
  claim: "sync, high speed: MPG beats MPC (cvel) in every race"
  players: [mpg, mpc_cvel]
  mode: sync
  speed: high
  paper_win_rate: 1.0
- id: C1b
  claim: "sync, low speed: MPG beats MPC (cvel) in every race"
  players: [mpg, mpc_cvel]
  mode: sync
  speed: low
  paper_win_rate: 1.0
- id: C3a
  claim: "async, low speed: MPG keeps its dominance"
  players: [mpg, mpc_cvel]
  mode: async
  speed: low
  paper_win_rate: null
- id: C3b
  claim: "async, high speed: MPG loses its edge to MPC (cvel)"
  players: [mpg, mpc_cvel]
  mode: async
  speed: high
  paper_win_rate: null
- id: C4a
  claim: "LMPG reliably beats MPC (cvel), high speed, sync"
  players: [lmpg, mpc_cvel]
  mode: sync
  speed: high
  paper_win_rate: null
- id: C4b
  claim: "LMPG reliably beats MPC (cvel), high speed, async"
  players: [lmpg, mpc_cvel]
  mode: async
  speed: high
  paper_win_rate: null
- id: C4c
  claim: "LMPG beats MPG, high speed, sync"
  players: [lmpg, mpg]
  mode: sync
  speed: high
  paper_win_rate: null
- id: C4d
  claim: "LMPG beats MPG, high speed, async"
  players: [lmpg, mpg]
  mode: async
  speed: high
  paper_win_rate: null
- id: C4e
  claim: "LMPG beats MPC (sopt), high speed, sync"
  players: [lmpg, mpc_sopt]
  mode: sync
  speed: high
  paper_win_rate: null
- id: C4f
  claim: "LMPG beats MPC (sopt), high speed, async"
  players: [lmpg, mpc_sopt]
  mode: async
  speed: high
  paper_win_rate: null
- id: C6a
  claim: "LMPG-GEN beats MPC (sopt) zero-shot, sync"
  players: [lmpg_gen, mpc_sopt]
  mode: sync
  speed: high
  paper_win_rate: null
- id: C6b
  claim: "LMPG-GEN beats MPC (sopt) zero-shot, async"
  players: [lmpg_gen, mpc_sopt]
  mode: async
  speed: high
  paper_win_rate: null
