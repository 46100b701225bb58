"""rsl-rl's VecEnv over the batched simulator: some UAVs learn, the others are flown by their controllers.

With one learner UAV this is a chain stage; with every UAV learning one shared policy it is the
``simultaneous_shared`` baseline (rsl-rl then sees num_envs x num_uavs envs). Rewards, dones and
observations of the learners are flattened env-major: row ``e * k + j`` is learner ``j`` of env ``e``.
"""

from __future__ import annotations

import time

import torch
from rsl_rl.env import VecEnv
from tensordict import TensorDict

from formation.config import EnvConfig, HeuristicConfig, RewardConfig
from formation.controllers import Controller, Pilots
from formation.heuristic import guided, heuristic_scale
from formation.kernels import CAUSES, clip_action
from formation.rewards import TERMS, shaping
from formation.sim import ForestSim


def learner_shaping(sim: ForestSim, actions: torch.Tensor, start: torch.Tensor, targets: torch.Tensor,
                    cause: torch.Tensor, success: torch.Tensor, reward: RewardConfig) -> torch.Tensor:
    """:func:`formation.rewards.shaping` of the learners for one step of an auto-resetting ``sim``, (E, k).

    ``actions`` (E, k, 3): the learners' requests as flown; ``start``, ``targets`` (E, k, 3): their positions
    before the step and their targets; ``cause`` (E, k), ``success`` (E, 1). The end-of-step position of an env
    that restarted in the step is gone from the state, so it is rebuilt from the executed velocity (the simulator
    moves p_new = p_old + dt * clip(a) the same way).
    """
    executed, _ = clip_action(actions, sim.params.max_speed, sim.params.ball)
    before = (targets - start).norm(dim=-1)
    after = (targets - start - sim.params.dt * executed).norm(dim=-1)
    return shaping(cause, success, before, after, reward.collision_penalty, reward.progress_weight,
                   reward.arrival_bonus)


class EpisodeStats:
    """Counts of the learners' episodes that ended since the last :meth:`take` (for train.jsonl)."""

    def __init__(self, device: torch.device):
        self.device = device
        self.clear()

    def clear(self) -> None:
        self.episodes = 0
        self.successes = 0
        self.causes = dict.fromkeys(CAUSES[1:], 0)
        self.timeouts = 0
        self.term_sums = torch.zeros(len(TERMS), device=self.device)
        self.length_sum = 0
        self.scale_sum = 0.0  # the heuristic's schedule multiplier, summed over the steps taken
        self.steps = 0

    def take(self) -> dict:
        n = max(self.episodes, 1)
        row = {"episodes": self.episodes, "success_rate": self.successes / n if self.episodes else None,
               "timeout_rate": self.timeouts / n if self.episodes else None,
               "episode_length": self.length_sum / n if self.episodes else None,
               "heuristic_scale": self.scale_sum / self.steps if self.steps else None}
        row.update({f"collision_{c}": v / n if self.episodes else None for c, v in self.causes.items()})
        row.update({t: float(v) / n if self.episodes else None for t, v in zip(TERMS, self.term_sums, strict=True)})
        self.clear()
        return row


class LearnerVecEnv(VecEnv):
    """The learners' view of ``num_envs`` batched forests, for rsl-rl's OnPolicyRunner.

    Args:
        env, reward, heuristic: task settings.
        pilots: who flies each UAV; the learners are the UAVs it leaves external (assigned ``None``).
        num_envs: parallel forests.
        device: torch device.
        seed: seed of the training episode stream (split ``train``).
        compile: the simulator's compile mode.
        sim: a simulator to use instead of a new one.
        episode_pool: (episode keys, fraction) for the new simulator's :meth:`ForestSim.set_episode_pool`: a
            fraction of the training episodes flies those episodes (``chain.hard_fraction``); None: the stream's own.
        teacher: a controller asked at every step for the learners' actions on the state they are about to act
            in, its answers kept in :attr:`labels` (``chain.anchor_lr``); it flies nothing. None: no labels.
    """

    def __init__(self, env: EnvConfig, reward: RewardConfig, heuristic: HeuristicConfig, pilots: Pilots,
                 num_envs: int, device: str | torch.device = "cpu", seed: int = 0, compile: str = "off",
                 sim: ForestSim | None = None, episode_pool: tuple[torch.Tensor, float] | None = None,
                 teacher: Controller | None = None):
        self.learners = pilots.external
        if not self.learners:
            raise ValueError("no learner: every UAV has a controller")
        self.env_cfg, self.reward_cfg, self.heuristic_cfg, self.pilots = env, reward, heuristic, pilots
        watched = torch.zeros(env.num_uavs, dtype=torch.bool)
        watched[self.learners] = reward.collision_ends_episode
        if sim is not None and episode_pool is not None:
            raise ValueError("episode_pool is for a new simulator: set it on the one given (set_episode_pool)")
        self.sim = sim or ForestSim(env, reward, num_envs, device=device, split="train", seed=seed, watched=watched,
                                    auto_reset=True, compile=compile, episode_pool=episode_pool)
        self.sim.watched = watched.to(self.sim.device)
        self.k = len(self.learners)
        self.num_envs = num_envs * self.k
        self.num_actions = 3
        self.max_episode_length = env.max_steps
        self.device = self.sim.device
        self.cfg = {"env": env.__dict__, "reward": reward.__dict__, "heuristic": heuristic.__dict__}
        self.progress = 0.0
        """Fraction of the stage done, in [0, 1]: drives the heuristic's schedule."""
        self.stats = EpisodeStats(self.device)
        self.timing = {"sim": 0.0, "teammates": 0.0} | ({"teacher": 0.0} if teacher is not None else {})
        self.teacher = teacher
        self.labels: list[torch.Tensor] = []
        """The teacher's actions for the learners, one (num_envs, 3) tensor per step since the last
        :meth:`take_labels`, rows as the observations'."""
        self._idx = torch.tensor(self.learners, device=self.device)
        self.recorder = None
        """A :class:`formation.rollouts.TrainingRecorder` of env 0's episodes, or None (off: no cost)."""

    @property
    def episode_length_buf(self) -> torch.Tensor:
        return self.sim.state.step.repeat_interleave(self.k)

    @episode_length_buf.setter
    def episode_length_buf(self, value: torch.Tensor) -> None:
        pass  # episode lengths belong to the simulator; rsl-rl only sets them for random starts

    def get_observations(self) -> TensorDict:
        obs = self.pilots.observations(self.sim)[:, self._idx].reshape(self.num_envs, -1)
        return TensorDict({"policy": obs}, batch_size=[self.num_envs], device=self.device)

    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        sim, st = self.sim, self.sim.state
        request = actions.view(sim.num_envs, self.k, 3)
        scale = heuristic_scale(self.heuristic_cfg, self.progress)
        self.stats.scale_sum += scale
        self.stats.steps += 1
        request = guided(request, st.pos, st.targets, self.heuristic_cfg, self._idx, scale)
        if self.teacher is not None:
            t = time.perf_counter()
            self.labels.append(self.teacher.act(sim)[:, self._idx].reshape(self.num_envs, 3).clone())
            self.timing["teacher"] += time.perf_counter() - t
        t0 = time.perf_counter()
        full = self.pilots.actions(sim, request)
        t1 = time.perf_counter()
        start, targets = st.pos.index_select(1, self._idx), st.targets.index_select(1, self._idx)  # contiguous copies
        if self.recorder is not None:
            self.recorder.before_step(sim)
        result = sim.step(full)
        if self.recorder is not None:
            self.recorder.after_step(sim, result, full)
        t2 = time.perf_counter()
        finished = result.done.nonzero().squeeze(-1)
        self.pilots.reset(finished)
        if self.teacher is not None:
            self.teacher.reset(finished)
        self.timing["teammates"] += t1 - t0
        self.timing["sim"] += t2 - t1
        terms = result.terms[:, self._idx].contiguous()  # the outcome is a strided view: sum a contiguous copy
        r = self.reward_cfg
        cause = result.cause[:, self._idx]
        extra = learner_shaping(sim, full[:, self._idx], start, targets, cause, result.success.unsqueeze(-1), r)
        rewards = (terms.sum(-1) + extra).reshape(-1)
        dones = result.done.repeat_interleave(self.k)
        time_outs = result.timeout.unsqueeze(-1).expand(-1, self.k)
        if r.teammate_crash == "cutoff":  # another UAV's collision ended it: bootstrap this learner's value
            crash_end = result.terminated & ~result.success
            time_outs = time_outs | (crash_end.unsqueeze(-1) & (cause == 0))
        extras = {"time_outs": time_outs.reshape(-1), "log": self._log(result)}
        return self.get_observations(), rewards, dones, extras

    def take_labels(self) -> torch.Tensor:
        """The teacher's labels since the last call, (steps, num_envs, 3), usable by autograd; the list is emptied."""
        if not self.labels:
            raise RuntimeError("no labels: this env has no teacher, or took no step since the last take_labels")
        labels, self.labels = torch.stack(self.labels), []
        return labels.clone()

    def _log(self, result) -> dict:
        done = result.done
        if not bool(done.any()):
            return {}
        ids = done.nonzero().squeeze(-1)
        sums = result.term_sums[ids][:, self._idx].contiguous()  # (D, k, 4)
        causes = result.episode_cause[ids]
        log = {f"/episode_reward/{t}": sums[..., j].reshape(-1) for j, t in enumerate(TERMS)}
        log["/metrics/success"] = result.success[ids].float()
        for code, cause in enumerate(CAUSES[1:], start=1):
            log[f"/termination/{cause}"] = (causes == code).float()
        log["/termination/time_out"] = result.timeout[ids].float()
        s = self.stats
        s.episodes += len(ids)
        s.successes += int(result.success[ids].sum())
        s.timeouts += int(result.timeout[ids].sum())
        for code, cause in enumerate(CAUSES[1:], start=1):
            s.causes[cause] += int((causes == code).sum())
        s.term_sums += sums.mean(1).sum(0)
        s.length_sum += int(result.steps[ids].sum())
        return log
