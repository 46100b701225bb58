"""Plain configuration dataclasses for the simulator, reward, heuristic, APF and evaluation.

These are the single source of every default (SPEC sections 1-7, 9, 10). ``formation`` never imports
Hydra: the runners register these same dataclasses as structured-config schemas and convert the composed
config back into them with ``OmegaConf.to_object``. ``validate_*`` functions reject impossible values with a
:class:`ConfigError` that names the offending key, before any work starts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

PATTERNS = ("grid3x3_yz", "grid3x3_xy", "v", "line")
ACTION_LIMITS = ("box", "ball")
HEURISTIC_SCHEDULES = ("constant", "linear_decay", "off")
APF_OUTPUTS = ("scale", "clip")
APF_GOALS = ("target", "geodesic")
GEODESIC_MAPS = ("forest", "sensed", "own")
SPLITS = ("train", "eval")
MCAP_COMPRESSIONS = ("fast", "small")
TEAMMATE_CRASHES = ("terminal", "cutoff")


class ConfigError(ValueError):
    """An impossible configuration value. ``key`` is the dotted config path, e.g. ``env.num_uavs``."""

    def __init__(self, key: str, message: str):
        super().__init__(f"{key}: {message}")
        self.key = key


@dataclass
class EnvConfig:
    """The world, the formation, the episode (SPEC 1-4, 7)."""

    num_uavs: int = 9
    """Number of UAVs (paper: 9)."""
    num_trees: int = 40
    """Trees per forest (paper: 40)."""
    tree_radius: float = 0.2
    """Tree cylinder radius, m (paper)."""
    tree_height: float = 8.0
    """Tree height, m (ours: taller than the flight band)."""
    uav_radius: float = 0.1
    """UAV sphere radius, m (paper)."""
    forest_x: tuple[float, float] = (0.5, 6.5)
    """Forest box along x, m (ours)."""
    forest_y: tuple[float, float] = (-4.0, 4.0)
    """Forest box along y, m (ours)."""
    tree_clearance_margin: float = 0.15
    """Extra horizontal gap, m, between a tree surface and any UAV start or target sphere (ours)."""
    min_tree_gap: float = 0.0
    """Minimum axis-to-axis distance between trees, m; 0 disables the rule (ours)."""
    start_center: tuple[float, float, float] = (0.0, 0.0, 2.5)
    """Formation centre at the start, m (ours)."""
    target_dx: tuple[float, float] = (5.0, 6.0)
    """Centre target minus start along x, uniform range, m (paper)."""
    target_dy: tuple[float, float] = (-2.0, 2.0)
    """Centre target minus start along y, uniform range, m (paper)."""
    target_dz: tuple[float, float] = (-2.0, 2.0)
    """Centre target minus start along z, uniform range, m (paper)."""
    min_target_z: float = 0.5
    """Lowest UAV target height, m; the centre target is raised until it holds (ours)."""
    pattern: str = "grid3x3_yz"
    """Formation pattern: grid3x3_yz, grid3x3_xy, v or line (ours: 3x3 wall facing the flight)."""
    spacing: float = 0.6
    """Distance between neighbouring formation slots, m (ours)."""
    dt: float = 0.1
    """Time step, s (paper)."""
    max_speed: float = 0.4
    """Action bound, m/s, per axis for ``box`` or on the norm for ``ball`` (paper: 0.4)."""
    action_limit: str = "box"
    """``box`` clips each axis (paper's Table 1), ``ball`` clips the norm (paper's text)."""
    leader_speed: float = 0.4
    """Virtual leader speed, m/s (paper)."""
    reach_radius: float = 0.2
    """A UAV has arrived when its centre is this close to its target, m (ours)."""
    max_steps: int = 500
    """Episode length limit, steps (paper)."""
    path_samples: int = 5
    """Sample points along each step's straight path for clearances and collisions (paper: n = 5)."""
    sense_radius: float = 1.5
    """Horizontal sensing radius for trees (observation, APF), m (paper)."""
    obs_trees: int = 6
    """Tree slots in the observation (paper: k = 6)."""
    normalize_dir: bool = False
    """Normalise the observation's direction-to-target to unit length (ours; paper: off)."""
    absent_neighbour: tuple[float, float, float] | None = None
    """Where a UAV with fewer than two other UAVs sees the missing ones, m (ours): the first missing neighbour slot
    holds a neighbour at this offset from the UAV's own formation slot, the second at minus it (neighbours holding
    their slots either side of it); null: zeros (SPEC 3)."""
    observed_spacing: float | None = None
    """The formation spacing the observation shows, m (ours): the other UAVs' relative positions are scaled by this
    over ``spacing``, so neighbours at their slots read as they would in a formation of this spacing; null: as they
    are (SPEC 3). For flying a policy in a formation of another spacing than it learned in."""
    observed_tree_radius: float | None = None
    """The tree radius the observation shows, m (ours): each seen tree's vector is lengthened by this less
    ``tree_radius``, so the gap to its surface reads as it would round a tree of this radius; null: the vector to
    the axis (SPEC 3). For flying a policy among trees of another size than it was trained among."""
    ground_collision: bool = True
    """Flying below z = uav_radius is a collision (ours: the paper has no ground plane)."""


@dataclass
class RewardConfig:
    """Reward weights (SPEC 5) and the training-episode options of SPEC 7 that are ours."""

    near_band: float = 0.35
    """Clearance, m, at or below which the -10 band starts (paper)."""
    danger_band: float = 0.22
    """Clearance, m, below which the -50 band starts (paper)."""
    near_penalty: float = -10.0
    """Penalty per sample point inside the near band (paper)."""
    danger_penalty: float = -50.0
    """Penalty per sample point inside the danger band (paper)."""
    uav_penalties: bool = True
    """Apply the same banded penalty to UAV clearance (paper: "similarly")."""
    alpha: float = 0.1
    """Path-cost weight alpha, per m/s of executed action (paper)."""
    beta: float = 0.05
    """Formation-keeping weight beta, m (paper)."""
    formation_eps: float = 0.01
    """The 0.01 m in R_fc's denominator (paper)."""
    velocity_bonus: float = 1.5
    """R_vs, given when |v - v_leader| is below velocity_tolerance (paper)."""
    velocity_tolerance: float = 0.05
    """m/s (paper)."""
    obstacle_scale: float = 1.0
    """Multiplier on R_obs (ours; paper: 1)."""
    collision_penalty: float = 0.0
    """Extra reward on the learner's collision step (ours; paper: 0)."""
    progress_weight: float = 0.0
    """Weight of a progress term: reduction of distance to target per step, per m (ours; paper: 0)."""
    arrival_bonus: float = 0.0
    """Reward on a successful episode end (ours; paper: 0)."""
    collision_ends_episode: bool = True
    """A learner collision ends its training episode (ours: the paper does not say)."""
    teammate_crash: str = "terminal"
    """How a learner sees a training episode that another UAV's collision ended (ours): ``terminal``, an end
    like its own (rsl-rl bootstraps nothing), or ``cutoff``, an end like the step limit's (rsl-rl's
    ``time_outs``: the learner's value is bootstrapped there). Only learners that did not collide themselves
    on that step are cut off; evaluation episodes are unchanged."""


@dataclass
class HeuristicConfig:
    """Heuristic velocity added to the learner's action in training only (SPEC 6)."""

    lam: float = 0.05
    """lambda, m/s (paper: 0.05)."""
    schedule: str = "constant"
    """constant, linear_decay (to 0 over a stage) or off."""
    eps: float = 1e-6
    """Guard on the Frobenius-norm denominator, m."""


@dataclass
class APFConfig:
    """Artificial potential field baseline (SPEC 9). Defaults are the tuned gains (README, "APF")."""

    k_slot: float = 1.2
    """Attraction to the formation slot p_des, 1/s."""
    k_target: float = 0.15
    """Attraction toward the own target, m/s (unit vector beyond 1 m)."""
    k_tree: float = 0.05
    """Tree repulsion gain, m^3/s."""
    tree_influence: float = 0.1
    """UAV-surface to tree-surface gap below which tree repulsion acts, m (<= sense radius)."""
    k_uav: float = 0.03
    """UAV repulsion gain, m^3/s."""
    uav_influence: float = 0.4
    """UAV clearance below which repulsion acts, m (<= sense radius)."""
    escape: bool = True
    """Bug-style wall-following escape from local minima (SPEC 13)."""
    escape_window: int = 20
    """Steps over which progress is measured."""
    escape_progress: float = 0.19
    """Progress toward the target, m, under which (over the window) the escape triggers."""
    escape_min_distance: float = 0.3
    """No escape when this close to the target, m."""
    escape_steps: int = 100
    """Longest escape, steps."""
    escape_gap: float = 0.05
    """Gap (UAV surface to tree surface) the boundary following keeps from the soft-nearest trees, m."""
    escape_leave: float = 0.19
    """An escape ends once the UAV is this much closer to its target than where it began, m."""
    escape_softness: float = 0.02
    """Temperature of the soft minimum over tree gaps that defines the followed boundary, m."""
    escape_gain: float = 2.0
    """Radial gain holding the boundary following on its level set, 1/s."""
    goal_taper: float = 0.0
    """Tree repulsion is scaled by min(1, d_target / goal_taper)^2, m; 0 disables the taper."""
    output: str = "scale"
    """``scale``: shrink the vector so its largest axis fits the bound; ``clip``: clip each axis."""
    goal: str = "target"
    """``target``: the goal attraction points straight at the own target (SPEC 9); ``geodesic`` (ours, privileged):
    down the shortest path to it around every tree of the forest (:mod:`formation.geodesic`)."""
    geodesic_cell: float = 0.1
    """Grid cell of the geodesic fields, m."""
    geodesic_band: float = 0.3
    """Clearance within which a geodesic path pays extra per metre, m."""
    geodesic_cost: float = 3.0
    """Extra cost per metre at zero clearance (falling quadratically to 0 at the band's edge)."""
    geodesic_map: str = "forest"
    """What the geodesic fields know: ``forest`` (every tree, privileged), ``sensed`` (ours: the trees any UAV of
    the formation has sensed so far, a map built in flight) or ``own`` (ours: the trees each UAV has sensed itself,
    no sharing; :mod:`formation.geodesic`)."""


@dataclass
class EvalConfig:
    """Evaluation protocol (SPEC 10)."""

    episodes: int = 1000
    """Episodes to run (ours; paper: 50)."""
    seed: int = 0
    """Evaluation seed; the forests of episode k depend on (split, seed, k) only."""
    split: str = "eval"
    """``eval`` for reported figures, ``train`` for tuning; the two never share an episode."""
    batch_size: int = 1000
    """Episodes simulated at once."""
    progress: bool = True
    """Show a progress bar."""
    rollouts: bool = True
    """Write every episode to ``rollouts.mcap`` and ``rollouts.rrd`` in the run dir (docs/rollout-format.md)."""
    mcap_compression: str = "fast"
    """zstd of the MCAP chunks: ``fast`` (level 1) or ``small`` (about 15% smaller MCAP, several times the
    compression time; :data:`formation.rollouts.ZSTD_SETTINGS`)."""
    shield: str = "none"
    """The safety filter of :mod:`formation.shield` on every UAV's requested velocity before it flies (ours):
    ``none`` (the controllers' actions as they are, the paper's evaluation), ``filter`` (the filter alone) or
    ``filter_apf`` (the filter, a UAV it blocks flying the APF for ``shield_fallback`` steps)."""
    shield_margin: float = 0.003
    """Gap, m, surface to surface, the filter keeps from trees, the ground and other UAVs (ours; tuned on the training
    split, README "A safety filter")."""
    shield_gamma: float = 1.0
    """Share of the gap beyond the margin a UAV may close in one step, in (0, 1] (ours; 1: all of it, the plain
    one-step filter)."""
    shield_sweeps: int = 10
    """Sweeps of Dykstra's projections over the filter's bounds per step (ours)."""
    shield_fallback: int = 150
    """Steps a UAV the filter blocks flies the APF instead of its own controller with ``shield=filter_apf`` (ours;
    tuned on the training split)."""
    shield_cut: float = 0.5
    """A UAV is blocked when the filter cuts its request by more than this share of its length, in (0, 1] (ours)."""


@dataclass
class SimConfig:
    """Where and how the simulator runs."""

    device: str = "cpu"
    """torch device for every tensor."""
    compile: str = "off"
    """``auto`` (compile when torch.compile works, else eager with a warning), ``on`` or ``off`` (eager)."""
    threads: int = 0
    """torch intra-op threads; 0 keeps torch's default."""
    retain_memory: bool = True
    """glibc malloc keeps freed memory for reuse instead of returning it to the kernel
    (:func:`formation.host.retain_freed_memory`; ours): fewer page faults, a resident size at the run's peak."""


@dataclass
class PPOConfig:
    """rsl-rl PPO for one learner (SPEC 8). Paper: lr, gamma, clip, [64, 64] ReLU, Gaussian; the rest ours."""

    learning_rate: float = 3e-4
    """Adam learning rate (paper)."""
    gamma: float = 0.99
    """Discount (paper)."""
    lam: float = 0.95
    """GAE lambda (ours)."""
    clip_param: float = 0.2
    """PPO clip epsilon (paper)."""
    clip_value_loss: bool = True
    """rsl-rl's clipped value loss (its default; the paper does not say): each update moves the critic's value of
    a sample at most ``clip_param`` from its value at collection time. False (ours) fits the returns unclipped."""
    num_learning_epochs: int = 5
    """Epochs per update (ours)."""
    num_mini_batches: int = 4
    """Mini-batches per epoch (ours)."""
    entropy_coef: float = 0.0
    """Entropy bonus (ours)."""
    value_loss_coef: float = 1.0
    """Value loss weight (ours)."""
    reward_scale: float = 1.0
    """Factor on the learner's reward before PPO stores it (ours; 1 = the paper's reward as it is). PPO's advantages
    are normalised per batch, so the actor's update hardly changes; the critic then fits returns of a size its Adam
    steps can reach. Logs and ``train.jsonl`` keep the unscaled reward."""
    max_grad_norm: float = 1.0
    """Gradient clip (ours)."""
    schedule: str = "fixed"
    """Learning-rate schedule: fixed (paper: one learning rate) or adaptive (KL-based, rsl-rl's default)."""
    desired_kl: float = 0.01
    """Target KL for the adaptive schedule (ours)."""
    hidden_dims: list[int] = field(default_factory=lambda: [64, 64])
    """Actor and critic hidden layers (paper)."""
    activation: str = "relu"
    """Hidden activation (paper)."""
    init_std: float = 1.0
    """Initial Gaussian std, m/s (rsl-rl's default; ours to change)."""
    std: str = "axis"
    """Exploration std: axis (the paper's and rsl-rl's default: one learned std per action axis, the same in
    every state) or state (ours: the actor also outputs a log std per state, rsl-rl's
    ``HeteroscedasticGaussianDistribution``, so it can explore more where it is stuck)."""
    min_std: float = 0.0
    """Floor on the exploration std, m/s (ours; 0 = rsl-rl's 1e-6): the std is clamped to it in rollouts and updates,
    so it cannot collapse below it (rsl-rl's ``std_range``)."""
    noise_correlation: float = 0.0
    """Correlation of the exploration noise from one rollout step to the next, in [0, 1) (ours; 0 = independent
    per step, the paper's and rsl-rl's): an AR(1) process with the same N(mean, std) per step, so a deviation lasts
    about 1 / (1 - rho) steps (``formation.noise.CorrelatedGaussianDistribution``; needs ``std=axis``)."""
    obs_normalization: bool = False
    """Empirical observation normalisation (ours)."""
    freeze_normalizer: bool = False
    """The actor's observation normaliser keeps the statistics the imitation fit left it, through every stage of
    PPO (ours; needs ``obs_normalization`` and ``chain.imitation_steps``). Otherwise rsl-rl goes on averaging every
    rollout into them, and a fitted actor's inputs shift under it as PPO's noisy rollouts enter the averages. The
    critic's normaliser goes on learning."""
    rnn_hidden_dim: int = 0
    """GRU memory between the observation and the MLP, hidden units (ours; 0 = none: the paper's feed-forward
    policy). rsl-rl's ``RNNModel`` for actor and critic, trained on whole rollout trajectories."""
    residual: str = "none"
    """none (the paper's: the policy's action is the UAV's velocity) or apf (ours: the policy learns a correction
    added to the APF's action, in training and evaluation; a fresh policy starts as the APF exactly)."""
    observe_base: bool = False
    """A residual policy also observes its base's action: 33 + 3 inputs (ours; needs ``residual=apf``). The APF's
    escape mode is memory the 33-dim observation does not hold; its action carries it."""
    observe_escape: bool = False
    """The policies also observe the escape state of an APF stepped along their own flight: 3 more inputs
    (:meth:`formation.apf.APF.escape_features`: the escape's turn, the fraction of its steps left, the turn kept
    for the next one; ours, needs ``apf.escape``). That APF flies nothing (unless it is a residual policy's base):
    it is memory the 33-dim observation lacks, computed from the UAV's own track, as on board."""
    observe_route: bool = False
    """The policies also observe each UAV's way to its target along the geodesic around every tree (ours,
    privileged: :class:`formation.geodesic.Route`, 3 more inputs, last; its grid and map from the ``geodesic_*`` keys
    of :attr:`TrainConfig.teacher`). A policy with it knows the forest through a planner, as a UAV with a map would,
    or with ``geodesic_map=sensed`` the trees its formation has sensed so far (``own``: the trees that UAV has
    sensed); the paper's do not."""
    residual_from_step: int = 0
    """A residual policy's correction is applied from this step of an episode on, in training and evaluation; before
    it the UAV flies the APF alone (ours; 0 = from the start; needs ``residual=apf``). The APF's trajectory up to
    that step is then the APF's exactly, so the episodes it finishes sooner stay its own."""
    mixed_precision: bool = False
    """bfloat16 autocast in the PPO update (rsl-rl's ``use_mixed_precision``; ours): faster where the CPU has
    AMX/AVX-512 bf16, rollouts and evaluation stay float32."""
    onednn: bool = True
    """The actor's and critic's linear layers multiply on oneDNN instead of MKL (ours; :mod:`formation.onednn`):
    the same network to float32 rounding, its products summed in another order, so a run differs from one with
    ``false`` as a run on another machine would; faster where MKL is slow (this project's AMD machines). Off
    under ``mixed_precision`` and where torch has no oneDNN."""
    num_envs: int = 1024
    """Parallel envs of the learner (ours)."""
    num_steps_per_env: int = 24
    """Rollout length per iteration (ours)."""
    save_interval: int = 50
    """Iterations between checkpoints inside a stage."""


@dataclass
class ChainConfig:
    """Chained training (SPEC 8) and the simultaneous baselines (SPEC 9)."""

    mode: str = "chain"
    """chain | simultaneous_shared (one policy for all UAVs) | simultaneous_independent (one PPO per UAV)."""
    order: list[int] | None = None
    """UAV training order; default the formation centre first, then the rest by index (ours)."""
    steps_per_stage: int = 1_000_000
    """Learner env steps per stage, num_envs x steps (paper: 1 M). 0 (ours): no PPO, each policy is its imitation
    (needs ``imitation_steps`` > 0 and a mode whose stages imitate: ``chain`` or ``simultaneous_shared``; the run
    has only the stages that imitate, ``rounds`` aside)."""
    rounds: int = 3
    """Refinement passes after the first (paper: up to 3)."""
    stage_eval_episodes: int = 100
    """Episodes of the quick evaluation after each stage (ours)."""
    stage_eval_fresh: bool = False
    """Each stage's quick evaluation, and its ``select_every`` scores, fly episodes of their own: stage k's are
    episodes k E .. (k + 1) E - 1 of the quick evaluation's stream, E = ``stage_eval_episodes`` (ours; false: every
    stage flies episodes 0 .. E - 1, so a policy kept by selection keeps the score it won on them)."""
    warm_start: bool = False
    """A UAV's first stage starts from the weights of the policy trained last (ours; paper: from scratch)."""
    imitation_steps: int = 0
    """APF demonstration env steps (num_envs x steps; each step gives every UAV's sample) the actor's mean is
    fitted to before a UAV's first stage (ours; 0 = off, the paper's start from scratch). A GRU actor
    (``ppo.rnn_hidden_dim`` > 0) is fitted along the demonstrated episodes, its memory restarting with each."""
    imitation_epochs: int = 10
    """Passes over the demonstrations when fitting (ours)."""
    imitation_rounds: int = 0
    """DAgger rounds after the APF fit (ours; 0 = the APF's demonstrations only). In each, the fitted actor flies
    every UAV of ``imitation_steps`` env steps of training episodes, the APF, stepped along the same trajectories,
    labels each state with the action it would take there, and the fit continues on all samples gathered so far."""
    imitation_round_epochs: int = 5
    """Passes over all samples gathered so far after each DAgger round (ours)."""
    anchor_lr: float = 0.0
    """Imitation during PPO (ours; 0 = off, the paper's: PPO alone). After every PPO update the actor's mean takes
    ``anchor_epochs`` passes of least-squares steps (Adam, this learning rate at the start of training) toward the
    APF's action on the states of that update's rollout, the APF stepped along the learners' own flight. The rate
    falls linearly to 0 at ``anchor_until`` of the whole run's PPO iterations; PPO alone after that."""
    anchor_until: float = 1.0
    """Fraction of the run's PPO iterations (over all stages) after which ``anchor_lr`` has fallen to 0 (ours)."""
    anchor_epochs: int = 1
    """Passes over each rollout's samples (in ``ppo.num_mini_batches`` mini-batches) of the anchor step (ours)."""
    critic_warmup: int = 0
    """PPO iterations at the start of an imitated stage in which only the critic learns (ours)."""
    rollout_every: int = 0
    """Log env 0's episodes to stages/<stage>/rollouts.mcap|.rrd every K PPO iterations; 0 = off (ours)."""
    select_every: int = 0
    """Every K PPO iterations of a stage, and at its start, score the learner's policy on the quick evaluation
    (``stage_eval_episodes`` training-split episodes); the stage keeps the best-scoring one, not the last
    (ours; 0 = off, the paper's: the last)."""
    select_margin: float = 0.0
    """With ``select_every``: a later policy replaces the stage's best only when it scores more than this much
    higher (success rate, e.g. 0.025 = 5 of 200 episodes; ours; 0: any higher score)."""
    hard_fraction: float = 0.0
    """Fraction of the training episodes drawn from the forests where the APF fails (ours; 0 = off, the paper's:
    every training episode fresh). The APF flies ``hard_screen`` training episodes first to find them."""
    hard_screen: int = 4000
    """Training episodes the APF flies, once per run, to find its failures for ``hard_fraction`` (ours)."""
    init_run: str | None = None
    """A finished run dir whose policy files start the actors (ours; None = off): each UAV's first stage starts
    from that run's ``policies/uav<i>.pt`` (``simultaneous_shared``: from ``uav<first learner>.pt``), its layers,
    memory and observation statistics; the exploration std starts at ``ppo.init_std`` and the critic afresh (with
    ``critic_warmup`` iterations in which only the critic learns). A policy file keeps the normaliser's
    statistics but not how many samples made them, so it needs ``ppo.freeze_normalizer=true`` where the actor
    normalises; it replaces the imitation (``imitation_steps`` must be 0)."""
    continue_episodes: bool = False
    """Each stage's envs go on with the episodes the previous stage's left in flight (its simulator and pilots),
    so a stage samples every phase of an episode (ours; false = the paper's setting as we read it: every stage
    starts all its envs at step 0, and a stage of 1 M samples is 19 iterations of 24 steps per env at 256 envs and 9
    learners: 456 steps, fewer than an episode that times out).
    Needs ``chain.mode=simultaneous_shared``, where the learners and pilots stay the same between stages. A resumed
    run starts the envs of the stage it resumes afresh; the anchor's APF (``chain.anchor_lr``), new in each stage,
    starts its escape memory afresh on the episodes in flight."""


@dataclass
class Config:
    """Everything the simulator and an evaluation need, grouped as in ``conf/``."""

    env: EnvConfig = field(default_factory=EnvConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    heuristic: HeuristicConfig = field(default_factory=HeuristicConfig)
    apf: APFConfig = field(default_factory=APFConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    sim: SimConfig = field(default_factory=SimConfig)


@dataclass
class TrainConfig(Config):
    """A training run: the task groups plus the chain, PPO and run settings."""

    chain: ChainConfig = field(default_factory=ChainConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    expert: APFConfig | None = None
    """The imitation's teacher (ours): the controller that labels the demonstrations of ``chain.imitation_steps``,
    the DAgger rounds and the anchor. None (the default): ``apf`` itself, overrides and all; ``apf@expert=geodesic``:
    the planner that knows the forest (any ``conf/apf`` preset, then ``expert.*`` overrides). ``apf`` stays what the
    teammates, the residual base, the escape monitor and the comparison fly."""
    seed: int = 0
    """Seeds everything: network initialisation, PPO sampling and the training episode stream."""
    @property
    def teacher(self) -> APFConfig:
        """The imitation's teacher: ``expert`` where set, else ``apf``."""
        return self.expert if self.expert is not None else self.apf

    resume: bool = False
    """Continue the run in hydra.run.dir from its last finished stage or checkpoint."""
    overwrite: bool = False
    """Allow starting afresh in a dir that already holds a run (its results are replaced)."""
    final_eval: bool = True
    """Evaluate the final policies against the APF on the same episodes at the end."""


def _positive(key: str, value: float) -> None:
    if not value > 0 or not math.isfinite(value):
        raise ConfigError(key, f"must be a positive number, got {value}")


def _non_negative(key: str, value: float) -> None:
    if not value >= 0 or not math.isfinite(value):
        raise ConfigError(key, f"must be zero or positive, got {value}")


def _range(key: str, pair: tuple[float, float], strict: bool = False) -> None:
    lo, hi = pair
    if not (lo < hi if strict else lo <= hi):
        raise ConfigError(key, f"must be [low, high] with low {'<' if strict else '<='} high, got {list(pair)}")


def _choice(key: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ConfigError(key, f"unknown value {value!r}; choose one of {', '.join(choices)}")


def validate_env(env: EnvConfig, prefix: str = "env") -> None:
    """Raise :class:`ConfigError` on the first impossible value of ``env``."""
    if env.num_uavs < 1:
        raise ConfigError(f"{prefix}.num_uavs", f"must be at least 1, got {env.num_uavs}")
    if env.num_trees < 0:
        raise ConfigError(f"{prefix}.num_trees", f"must be zero or positive, got {env.num_trees}")
    for key in ("tree_radius", "tree_height", "uav_radius", "dt", "max_speed", "leader_speed", "reach_radius",
                "sense_radius", "spacing"):
        _positive(f"{prefix}.{key}", getattr(env, key))
    for key in ("tree_clearance_margin", "min_tree_gap"):
        _non_negative(f"{prefix}.{key}", getattr(env, key))
    if env.max_steps < 1:
        raise ConfigError(f"{prefix}.max_steps", f"must be at least 1, got {env.max_steps}")
    if env.path_samples < 1:
        raise ConfigError(f"{prefix}.path_samples", f"must be at least 1, got {env.path_samples}")
    if env.obs_trees < 0:
        raise ConfigError(f"{prefix}.obs_trees", f"must be zero or positive, got {env.obs_trees}")
    _range(f"{prefix}.forest_x", env.forest_x, strict=True)
    _range(f"{prefix}.forest_y", env.forest_y, strict=True)
    for key in ("target_dx", "target_dy", "target_dz"):
        _range(f"{prefix}.{key}", getattr(env, key))
    if env.absent_neighbour is not None and (len(env.absent_neighbour) != 3
                                             or not all(math.isfinite(x) for x in env.absent_neighbour)):
        raise ConfigError(f"{prefix}.absent_neighbour", f"must be null or [x, y, z] in m, got {env.absent_neighbour}")
    if env.observed_spacing is not None:
        _positive(f"{prefix}.observed_spacing", env.observed_spacing)
    if env.observed_tree_radius is not None:
        _positive(f"{prefix}.observed_tree_radius", env.observed_tree_radius)
    _choice(f"{prefix}.pattern", env.pattern, PATTERNS)
    _choice(f"{prefix}.action_limit", env.action_limit, ACTION_LIMITS)
    min_spacing = 2 * env.uav_radius + 0.2
    if env.num_uavs > 1 and env.spacing < min_spacing - 1e-9:
        raise ConfigError(f"{prefix}.spacing", f"must be at least 2 * uav_radius + 0.2 = {min_spacing:g} m, "
                                               f"got {env.spacing}")
    _check_tree_capacity(env, prefix)


def _check_tree_capacity(env: EnvConfig, prefix: str) -> None:
    """Reject forests the rejection rules cannot place: a packing bound (random sequential packing jams
    near 54.7% coverage), then a trial draw of a few forests."""
    if env.num_trees == 0:
        return
    if env.min_tree_gap > 0:
        _check_packing(env, prefix)
    import torch

    from formation.forest import ForestError, sample_layout
    from formation.patterns import formation_offsets

    offsets = torch.as_tensor(formation_offsets(env.pattern, env.num_uavs, env.spacing), dtype=torch.float32)
    try:
        sample_layout(torch.arange(4), offsets, env)
    except ForestError as err:
        raise ConfigError(f"{prefix}.num_trees", str(err)) from err


def _check_packing(env: EnvConfig, prefix: str) -> None:
    width = env.forest_x[1] - env.forest_x[0] + env.min_tree_gap
    height = env.forest_y[1] - env.forest_y[0] + env.min_tree_gap
    coverage = env.num_trees * math.pi * (env.min_tree_gap / 2) ** 2 / (width * height)
    if coverage > 0.5:
        raise ConfigError(f"{prefix}.num_trees", f"{env.num_trees} trees {env.min_tree_gap} m apart cannot be placed "
                                                 f"in the {width:g} x {height:g} m forest box "
                                                 f"(coverage {coverage:.2f} > 0.5)")


def validate_reward(reward: RewardConfig, prefix: str = "reward") -> None:
    _non_negative(f"{prefix}.danger_band", reward.danger_band)
    if reward.near_band < reward.danger_band:
        raise ConfigError(f"{prefix}.near_band", f"must be at least danger_band ({reward.danger_band}), "
                                                 f"got {reward.near_band}")
    _positive(f"{prefix}.formation_eps", reward.formation_eps)
    _non_negative(f"{prefix}.velocity_tolerance", reward.velocity_tolerance)
    for key in ("alpha", "beta", "obstacle_scale", "progress_weight"):
        _non_negative(f"{prefix}.{key}", getattr(reward, key))
    _choice(f"{prefix}.teammate_crash", reward.teammate_crash, TEAMMATE_CRASHES)


def validate_heuristic(heuristic: HeuristicConfig, prefix: str = "heuristic") -> None:
    _non_negative(f"{prefix}.lam", heuristic.lam)
    _positive(f"{prefix}.eps", heuristic.eps)
    _choice(f"{prefix}.schedule", heuristic.schedule, HEURISTIC_SCHEDULES)


def validate_apf(apf: APFConfig, env: EnvConfig, prefix: str = "apf") -> None:
    for key in ("k_slot", "k_target", "k_tree", "k_uav", "escape_progress", "escape_min_distance", "escape_gap",
                "escape_leave", "escape_gain", "goal_taper"):
        _non_negative(f"{prefix}.{key}", getattr(apf, key))
    for key in ("tree_influence", "uav_influence"):
        value = getattr(apf, key)
        _positive(f"{prefix}.{key}", value)
        if value > env.sense_radius:
            raise ConfigError(f"{prefix}.{key}", f"must not exceed env.sense_radius ({env.sense_radius}), got {value}")
    _positive(f"{prefix}.escape_softness", apf.escape_softness)
    for key in ("escape_window", "escape_steps"):
        if getattr(apf, key) < 1:
            raise ConfigError(f"{prefix}.{key}", f"must be at least 1, got {getattr(apf, key)}")
    _choice(f"{prefix}.output", apf.output, APF_OUTPUTS)
    _choice(f"{prefix}.goal", apf.goal, APF_GOALS)
    if not 0 < apf.geodesic_cell <= 0.25:
        raise ConfigError(f"{prefix}.geodesic_cell", f"must be in (0, 0.25] m, got {apf.geodesic_cell}")
    _positive(f"{prefix}.geodesic_band", apf.geodesic_band)
    _non_negative(f"{prefix}.geodesic_cost", apf.geodesic_cost)
    _choice(f"{prefix}.geodesic_map", apf.geodesic_map, GEODESIC_MAPS)


SHIELDS = ("none", "filter", "filter_apf")
"""The choices of ``eval.shield``."""


def validate_eval(ev: EvalConfig, prefix: str = "eval") -> None:
    if ev.episodes < 1:
        raise ConfigError(f"{prefix}.episodes", f"must be at least 1, got {ev.episodes}")
    if ev.batch_size < 1:
        raise ConfigError(f"{prefix}.batch_size", f"must be at least 1, got {ev.batch_size}")
    if not 0 <= ev.seed < 2**32:  # rng hashes the seed's low 32 bits: larger seeds would repeat smaller ones
        raise ConfigError(f"{prefix}.seed", f"must be in [0, 2**32), got {ev.seed}")
    _choice(f"{prefix}.split", ev.split, SPLITS)
    _choice(f"{prefix}.mcap_compression", ev.mcap_compression, MCAP_COMPRESSIONS)
    if not 0.0 <= ev.shield_margin < math.inf:
        raise ConfigError(f"{prefix}.shield_margin", f"must be zero or positive, got {ev.shield_margin}")
    if not 0.0 < ev.shield_gamma <= 1.0:
        raise ConfigError(f"{prefix}.shield_gamma", f"must be in (0, 1], got {ev.shield_gamma}")
    if ev.shield_sweeps < 1:
        raise ConfigError(f"{prefix}.shield_sweeps", f"must be at least 1, got {ev.shield_sweeps}")
    _choice(f"{prefix}.shield", ev.shield, SHIELDS)
    if ev.shield_fallback < 1:
        raise ConfigError(f"{prefix}.shield_fallback", f"must be at least 1, got {ev.shield_fallback}")
    if not 0.0 < ev.shield_cut <= 1.0:
        raise ConfigError(f"{prefix}.shield_cut", f"must be in (0, 1], got {ev.shield_cut}")


def validate_sim(sim: SimConfig, prefix: str = "sim") -> None:
    _choice(f"{prefix}.compile", sim.compile, ("auto", "on", "off"))
    if sim.threads < 0:
        raise ConfigError(f"{prefix}.threads", f"must be zero or positive, got {sim.threads}")
    import torch

    try:
        device = torch.device(sim.device)
    except RuntimeError as err:
        raise ConfigError(f"{prefix}.device", f"not a torch device: {sim.device!r}") from err
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"{prefix}.device", f"{sim.device!r} requested but CUDA is not available")


def validate_ppo(ppo: PPOConfig, prefix: str = "ppo") -> None:
    for key in ("learning_rate", "init_std", "clip_param", "desired_kl", "reward_scale"):
        _positive(f"{prefix}.{key}", getattr(ppo, key))
    for key in ("gamma", "lam"):
        value = getattr(ppo, key)
        if not 0 <= value <= 1:
            raise ConfigError(f"{prefix}.{key}", f"must be in [0, 1], got {value}")
    for key in ("num_learning_epochs", "num_mini_batches", "num_envs", "num_steps_per_env", "save_interval"):
        if getattr(ppo, key) < 1:
            raise ConfigError(f"{prefix}.{key}", f"must be at least 1, got {getattr(ppo, key)}")
    if ppo.rnn_hidden_dim < 0:
        raise ConfigError(f"{prefix}.rnn_hidden_dim", f"must be zero (no memory) or positive, got {ppo.rnn_hidden_dim}")
    if not ppo.hidden_dims or min(ppo.hidden_dims) < 1:
        raise ConfigError(f"{prefix}.hidden_dims", f"must be a non-empty list of positive sizes, got {ppo.hidden_dims}")
    _choice(f"{prefix}.schedule", ppo.schedule, ("fixed", "adaptive"))
    _choice(f"{prefix}.residual", ppo.residual, ("none", "apf"))
    _choice(f"{prefix}.std", ppo.std, ("axis", "state"))
    if ppo.observe_base and ppo.residual == "none":
        raise ConfigError(f"{prefix}.observe_base", "observes the base a residual policy flies on: it needs "
                          f"{prefix}.residual=apf")
    if not 0.0 <= ppo.min_std <= ppo.init_std:
        raise ConfigError(f"{prefix}.min_std", f"must be in [0, {prefix}.init_std = {ppo.init_std}] (0 = no floor), "
                          f"got {ppo.min_std}")
    if not 0.0 <= ppo.noise_correlation < 1.0:
        raise ConfigError(f"{prefix}.noise_correlation", f"must be in [0, 1), got {ppo.noise_correlation}")
    if ppo.noise_correlation > 0 and ppo.std != "axis":
        raise ConfigError(f"{prefix}.noise_correlation", f"correlates the noise of one std per axis: it needs "
                          f"{prefix}.std=axis")
    if ppo.residual_from_step < 0:
        raise ConfigError(f"{prefix}.residual_from_step", f"must be zero (from the start) or a step, got "
                          f"{ppo.residual_from_step}")
    if ppo.residual_from_step > 0 and ppo.residual == "none":
        raise ConfigError(f"{prefix}.residual_from_step", "delays the correction a residual policy adds to its base: "
                          f"it needs {prefix}.residual=apf")
    _choice(f"{prefix}.activation", ppo.activation, ("relu", "elu", "tanh", "selu", "leaky_relu", "gelu"))


def validate_chain(chain: ChainConfig, num_uavs: int, prefix: str = "chain") -> None:
    _choice(f"{prefix}.mode", chain.mode, ("chain", "simultaneous_shared", "simultaneous_independent"))
    if chain.steps_per_stage < 0:
        raise ConfigError(f"{prefix}.steps_per_stage", f"must be zero or positive, got {chain.steps_per_stage}")
    if chain.steps_per_stage == 0 and (chain.imitation_steps <= 0 or chain.mode == "simultaneous_independent"):
        raise ConfigError(f"{prefix}.steps_per_stage", "0 (no PPO) needs an imitated start: chain.imitation_steps > 0 "
                                                       "in mode chain or simultaneous_shared")
    if chain.rounds < 0:
        raise ConfigError(f"{prefix}.rounds", f"must be zero or positive, got {chain.rounds}")
    if chain.stage_eval_episodes < 0:
        raise ConfigError(f"{prefix}.stage_eval_episodes", f"must be zero or positive, got {chain.stage_eval_episodes}")
    if chain.order is not None:
        bad = [u for u in chain.order if not 0 <= u < num_uavs]
        if bad:
            raise ConfigError(f"{prefix}.order", f"names UAV {bad[0]}, which does not exist (num_uavs = {num_uavs})")
        if len(set(chain.order)) != len(chain.order):
            twice = next(u for u in chain.order if chain.order.count(u) > 1)
            raise ConfigError(f"{prefix}.order", f"names UAV {twice} twice")
        if not chain.order:
            raise ConfigError(f"{prefix}.order", "must name at least one UAV")
    for key in ("imitation_steps", "imitation_epochs", "imitation_rounds", "imitation_round_epochs", "critic_warmup",
                "rollout_every", "select_every", "anchor_epochs"):
        if getattr(chain, key) < 0:
            raise ConfigError(f"{prefix}.{key}", f"must be zero or positive, got {getattr(chain, key)}")
    if not 0 <= chain.select_margin < 1:
        raise ConfigError(f"{prefix}.select_margin", f"must be in [0, 1), got {chain.select_margin}")
    if chain.select_every > 0 and chain.stage_eval_episodes == 0:
        raise ConfigError(f"{prefix}.select_every", "scores policies on the quick evaluation: needs "
                          f"{prefix}.stage_eval_episodes > 0")
    if not chain.anchor_lr >= 0:
        raise ConfigError(f"{prefix}.anchor_lr", f"must be zero or positive, got {chain.anchor_lr}")
    if chain.anchor_lr > 0 and not 0 < chain.anchor_until <= 1:
        raise ConfigError(f"{prefix}.anchor_until", f"must be in (0, 1], got {chain.anchor_until}")
    if chain.anchor_lr > 0 and chain.anchor_epochs < 1:
        raise ConfigError(f"{prefix}.anchor_epochs", f"must be at least 1 with {prefix}.anchor_lr > 0, got "
                          f"{chain.anchor_epochs}")
    if not 0 <= chain.hard_fraction <= 1:
        raise ConfigError(f"{prefix}.hard_fraction", f"must be in [0, 1], got {chain.hard_fraction}")
    if chain.hard_fraction > 0 and chain.hard_screen < 1:
        raise ConfigError(f"{prefix}.hard_screen", f"must be at least 1 to find hard episodes, got {chain.hard_screen}")
    if chain.continue_episodes and chain.mode != "simultaneous_shared":
        raise ConfigError(f"{prefix}.continue_episodes", "keeps one simulator and its pilots from stage to stage: "
                          f"needs {prefix}.mode=simultaneous_shared, got {chain.mode}")
    if chain.select_every > 0 and chain.mode == "simultaneous_independent":
        raise ConfigError(f"{prefix}.select_every", "is not available in mode simultaneous_independent")


def validate(cfg: Config) -> None:
    """Validate every group of ``cfg``; raises :class:`ConfigError` naming the first bad key."""
    validate_env(cfg.env)
    validate_reward(cfg.reward)
    validate_heuristic(cfg.heuristic)
    validate_apf(cfg.apf, cfg.env)
    validate_eval(cfg.eval)
    validate_sim(cfg.sim)
    if isinstance(getattr(cfg, "ppo", None), PPOConfig):
        validate_ppo(cfg.ppo)
        if cfg.ppo.observe_escape and not cfg.apf.escape:
            raise ConfigError("ppo.observe_escape", "observes the APF's escape state, which apf.escape=false turns "
                              "off: set apf.escape=true")
        if cfg.ppo.residual_from_step >= cfg.env.max_steps:
            raise ConfigError("ppo.residual_from_step", f"must be below env.max_steps ({cfg.env.max_steps}): from "
                              f"step {cfg.ppo.residual_from_step} on no episode is left to correct")
    if isinstance(getattr(cfg, "expert", None), APFConfig):
        validate_apf(cfg.expert, cfg.env, "expert")
    if isinstance(getattr(cfg, "chain", None), ChainConfig):
        validate_chain(cfg.chain, cfg.env.num_uavs)
        if cfg.chain.mode == "simultaneous_independent" and cfg.chain.imitation_steps > 0:
            raise ConfigError("chain.imitation_steps", "is not supported with chain.mode=simultaneous_independent "
                              "(chain and simultaneous_shared fit their fresh actors): set it to 0")
        started = cfg.chain.imitation_steps > 0 or bool(cfg.chain.init_run)
        if cfg.ppo.freeze_normalizer and not (cfg.ppo.obs_normalization and started):
            raise ConfigError("ppo.freeze_normalizer", "keeps the observation statistics of the APF imitation fit "
                              "or of chain.init_run's policies: needs ppo.obs_normalization=true and "
                              "chain.imitation_steps > 0 or chain.init_run")
        if cfg.chain.init_run:
            if cfg.chain.imitation_steps > 0:
                raise ConfigError("chain.init_run", "starts the actors from a finished run's policies, which replaces "
                                  "the imitation fit: set chain.imitation_steps=0")
            if cfg.chain.mode == "simultaneous_independent":
                raise ConfigError("chain.init_run", "is not supported with chain.mode=simultaneous_independent")
            if cfg.ppo.std == "state":
                raise ConfigError("chain.init_run", "a policy file holds the mean's layers only, not a per-state std: "
                                  "ppo.std=state starts from scratch")
            if cfg.ppo.obs_normalization and not cfg.ppo.freeze_normalizer:
                raise ConfigError("chain.init_run", "a policy file keeps its observation statistics but not how many "
                                  "samples made them: set ppo.freeze_normalizer=true (or ppo.obs_normalization=false)")
        if cfg.chain.imitation_rounds > 0 and cfg.chain.imitation_steps == 0:
            raise ConfigError("chain.imitation_rounds", "continues the APF imitation fit: needs chain.imitation_steps "
                              "> 0")
        if cfg.chain.anchor_lr > 0:
            if cfg.ppo.residual != "none":
                raise ConfigError("chain.anchor_lr", "pulls the actor toward the APF's action, which a residual policy "
                                  "(ppo.residual=apf) already flies on: set it to 0")
            if cfg.chain.mode == "simultaneous_independent":
                raise ConfigError("chain.anchor_lr", "is not supported with chain.mode=simultaneous_independent")
        if cfg.ppo.residual != "none" and cfg.chain.imitation_steps > 0:
            raise ConfigError("chain.imitation_steps", "fits an actor to the APF, which a residual policy "
                              "(ppo.residual=apf) already flies on: set it to 0")
    seed = getattr(cfg, "seed", None)
    if seed is not None and not 0 <= seed < 2**32:  # the training episode stream hashes its low 32 bits
        raise ConfigError("seed", f"must be in [0, 2**32), got {seed}")
