# The world, the formation and the episode (SPEC 1-4, 7). paper = the paper's value, ours = our choice.
defaults:
  - env_schema
  - _self_

# number of UAVs (paper: 9)
num_uavs: 9
# trees per forest (paper: 40)
num_trees: 40
# tree cylinder radius, m (paper)
tree_radius: 0.2
# tree height, m (ours: taller than the flight band)
tree_height: 8.0
# UAV sphere radius, m (paper)
uav_radius: 0.1
# forest box along x, [low, high] m (ours: about 0.85 trees/m^2)
forest_x: [0.5, 6.5]
# forest box along y, [low, high] m (ours)
forest_y: [-4.0, 4.0]
# extra horizontal gap between a tree surface and any UAV start or target sphere, m (ours)
tree_clearance_margin: 0.15
# minimum axis-to-axis distance between trees, m; 0 disables the rule (ours, off by default)
min_tree_gap: 0.0
# formation centre at the start, [x, y, z] m (ours)
start_center: [0.0, 0.0, 2.5]
# centre target minus start along x, uniform [low, high] m (paper: 5-6 m ahead)
target_dx: [5.0, 6.0]
# centre target minus start along y, uniform [low, high] m (paper: +-2)
target_dy: [-2.0, 2.0]
# centre target minus start along z, uniform [low, high] m (paper: +-2)
target_dz: [-2.0, 2.0]
# lowest UAV target height, m; the centre target is raised until it holds (ours)
min_target_z: 0.5
# formation pattern: grid3x3_yz | grid3x3_xy | v | line (ours: a 3x3 wall facing the flight direction)
pattern: grid3x3_yz
# distance between neighbouring formation slots, m (ours)
spacing: 0.6
# time step, s (paper)
dt: 0.1
# action bound, m/s: per axis for box, on the norm for ball (paper: 0.4)
max_speed: 0.4
# box clips each axis (paper's Table 1) | ball clips the norm (paper's text)
action_limit: box
# virtual leader speed, m/s (paper)
leader_speed: 0.4
# a UAV has arrived within this distance of its target, m (ours)
reach_radius: 0.2
# episode step limit, steps (paper: 500)
max_steps: 500
# sample points along each step's straight path for clearances and collisions, count (paper: n = 5)
path_samples: 5
# horizontal tree sensing radius for the observation and the APF, m (paper: 1.5)
sense_radius: 1.5
# tree slots in the observation, count (paper: k = 6)
obs_trees: 6
# normalise the observation's direction-to-target to unit length, bool (ours; paper: off)
normalize_dir: false
# where a UAV with fewer than two other UAVs sees the missing ones, [x, y, z] m or null (ours; null: zeros, SPEC 3):
# the first missing neighbour at this offset from the UAV's own slot, the second at minus it
absent_neighbour: null
# the formation spacing the observation shows, m or null (ours; null: as they are, SPEC 3): the other UAVs'
# relative positions are scaled by this over spacing
observed_spacing: null
# the tree radius the observation shows, m or null (ours; null: the vector to the tree's axis, SPEC 3): each seen
# tree's vector is lengthened by this less tree_radius, as if the gap to its surface were round a tree of this size
observed_tree_radius: null
# flying below z = uav_radius is a collision, bool (ours: the paper has no ground plane)
ground_collision: true
