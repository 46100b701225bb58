env:
  num_uavs: 9
  num_trees: 40
  tree_radius: 0.2
  tree_height: 8.0
  uav_radius: 0.1
  forest_x:
  - 0.5
  - 6.5
  forest_y:
  - -4.0
  - 4.0
  tree_clearance_margin: 0.15
  min_tree_gap: 0.0
  start_center:
  - 0.0
  - 0.0
  - 2.5
  target_dx:
  - 5.0
  - 6.0
  target_dy:
  - -2.0
  - 2.0
  target_dz:
  - -2.0
  - 2.0
  min_target_z: 0.5
  pattern: grid3x3_yz
  spacing: 0.6
  dt: 0.1
  max_speed: 0.4
  action_limit: box
  leader_speed: 0.4
  reach_radius: 0.2
  max_steps: 500
  path_samples: 5
  sense_radius: 1.5
  obs_trees: 6
  normalize_dir: false
  absent_neighbour: null
  observed_spacing: null
  observed_tree_radius: null
  ground_collision: true
reward:
  near_band: 0.35
  danger_band: 0.22
  near_penalty: -10.0
  danger_penalty: -50.0
  uav_penalties: true
  alpha: 0.1
  beta: 0.05
  formation_eps: 0.01
  velocity_bonus: 1.5
  velocity_tolerance: 0.05
  obstacle_scale: 1.0
  collision_penalty: 0.0
  progress_weight: 0.0
  arrival_bonus: 0.0
  collision_ends_episode: true
  teammate_crash: terminal
heuristic:
  lam: 0.05
  schedule: constant
  eps: 1.0e-06
apf:
  k_slot: 1.2
  k_target: 0.15
  k_tree: 0.05
  tree_influence: 0.1
  k_uav: 0.03
  uav_influence: 0.4
  escape: true
  escape_window: 20
  escape_progress: 0.19
  escape_min_distance: 0.3
  escape_steps: 100
  escape_gap: 0.05
  escape_leave: 0.19
  escape_softness: 0.02
  escape_gain: 2.0
  goal_taper: 0.0
  output: scale
  goal: target
  geodesic_cell: 0.1
  geodesic_band: 0.3
  geodesic_cost: 3.0
  geodesic_map: forest
eval:
  episodes: 1000
  seed: 2
  split: eval
  batch_size: 1000
  progress: false
  rollouts: false
  mcap_compression: fast
  shield: none
  shield_margin: 0.003
  shield_gamma: 1.0
  shield_sweeps: 10
  shield_fallback: 150
  shield_cut: 0.5
sim:
  device: cpu
  compile: 'off'
  threads: 1
  retain_memory: true
controller: ppo
run: results/ours_shared_dagger_own_gru128_rounds6_no_ppo/seed2
ensemble: []
overwrite: true
