"""Imitation warm start (ours): fit a UAV's first policy to the APF before PPO takes over.

The paper trains every policy from scratch, guided in training by the heuristic velocity. This option
gives PPO a better starting point: the APF flies every UAV of a batch of training episodes, and the
actor's mean is fitted by least squares to the APF's velocity on the observations it saw (every UAV's
samples: the observation is local, so one fit serves any slot). The APF only guides training, like the
heuristic: the evaluated policy is the PPO-trained network alone, which never sees the APF's internal
escape state (unless ``ppo.observe_escape`` gives it that state, from an APF stepped along its own flight).
``chain.critic_warmup`` then lets the critic learn the new actor's values for a few PPO iterations before the
actor moves, so the first policy-gradient steps do not follow a random critic.

A recurrent actor (rsl-rl ``RNNModel``, ``ppo.rnn_hidden_dim`` > 0) is fitted on the same demonstrations kept
as sequences, one per UAV of each env, by truncated backpropagation through time: its GRU state starts at zero
at each episode's first step, as in rollouts and evaluation, and is carried (detached) from one window to the
next.

A policy fitted this way flies worse than its small error suggests: its own mistakes take it to states the APF's
demonstrations never visit. ``chain.imitation_rounds`` adds DAgger rounds (Ross, Gordon and Bagnell, 2011): the
fitted actor flies every UAV, the APF, stepped along the same trajectories so that its escape state follows the
flight, labels each visited state with the action it would take there, and the fit continues on all samples so far.

``chain.anchor_lr`` keeps the imitation going during PPO (:class:`Anchor`): after every PPO update, least-squares
steps pull the actor's mean toward the APF's actions on the states of that update's rollout.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import torch
from tensordict import TensorDict

from formation.apf import APF
from formation.config import TrainConfig
from formation.geodesic import Route, route_grid
from formation.policies import FrozenPolicies, policy_from_actor, save_atomic
from formation.sim import ForestSim

Demonstrations = tuple[torch.Tensor, torch.Tensor, torch.Tensor]
"""``(obs, actions, starts)`` of :func:`apf_sequences` and :func:`policy_sequences`."""


def apf_sequences(cfg: TrainConfig, num_envs: int, steps: int, seed: int
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Observations and APF actions of every UAV over ``steps`` batched steps of training episodes, in time order.

    Returns:
        ``(obs, actions, starts)``, shapes (steps, num_envs * N, obs_dim), (steps, num_envs * N, 3) in m/s and
        (steps, num_envs * N), bool: True where a sequence's sample is the first step of an episode. Column
        ``e * N + n`` is UAV n of env e, as in ``sim.obs.reshape(-1, obs_dim)``; obs_dim is 33, or 36 with
        ``ppo.observe_escape`` (the APF's escape state after the task's observation).
    """
    return _labelled_sequences(cfg, num_envs, steps, seed, policy=None)


def policy_sequences(cfg: TrainConfig, actor: torch.nn.Module, num_envs: int, steps: int, seed: int
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`apf_sequences` with ``actor`` (its deterministic mean, frozen) flying every UAV: the states are the
    policy's own, each labelled with the action the APF, stepped along the same trajectory (its escape state
    included), would take there. One DAgger round's data."""
    return _labelled_sequences(cfg, num_envs, steps, seed, policy_from_actor(actor, cfg.ppo.activation))


def _labelled_sequences(cfg: TrainConfig, num_envs: int, steps: int, seed: int, policy: dict | None
                        ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Every UAV flown by ``policy`` (the teacher where None) and labelled by the teacher (``cfg.teacher``: the APF
    unless ``apf@expert`` picks another), whose state follows the flight. With ``ppo.observe_escape`` the
    observations end with the APF's (``cfg.apf``) escape state, as the policy sees it."""
    device = torch.device(cfg.sim.device)
    n = cfg.env.num_uavs
    sim = ForestSim(cfg.env, cfg.reward, num_envs, device=device, split="train", seed=seed, auto_reset=True)
    teacher = APF(cfg.teacher, cfg.env, num_envs, n, device)
    # the escape state the policy observes is the APF's (cfg.apf); where the teacher is that APF it is the same object
    apf = teacher if cfg.expert is None or not cfg.ppo.observe_escape else APF(cfg.apf, cfg.env, num_envs, n, device)

    route = (Route(cfg.env, num_envs, n, device, route_grid(cfg.teacher), fields=teacher.fields)  # a planner's, shared
             if cfg.ppo.observe_route else None)

    def observe(sim: ForestSim) -> torch.Tensor:  # called after apf.act on the same state
        parts = [sim.obs] + ([apf.escape_features()] if cfg.ppo.observe_escape else [])
        return torch.cat(parts + ([route.features(sim)] if route is not None else []), dim=-1)

    pilot = (None if policy is None else
             FrozenPolicies(dict.fromkeys(range(n), policy), cfg.sim.device, observe=observe))
    obs, actions, starts = [], [], []
    first = torch.ones(num_envs, dtype=torch.bool, device=device)
    with torch.inference_mode():
        for _ in range(steps):
            label = teacher.act(sim)  # every call advances the APF's escape state along the flown trajectory
            if apf is not teacher:
                apf.act(sim)
            seen = observe(sim)
            act = label if pilot is None else pilot.act(sim)
            obs.append(seen.reshape(-1, seen.shape[-1]).clone())
            actions.append(label.reshape(-1, 3).clone())
            starts.append(first.repeat_interleave(n))
            before = sim.state.episode.clone()
            sim.step(act)
            first = sim.state.episode != before
            restarted = first.nonzero().squeeze(-1)
            teacher.reset(restarted)  # and the route's fields where they are the teacher's
            if route is not None and route.fields is not teacher.fields:
                route.reset(restarted)
            if apf is not teacher:
                apf.reset(restarted)
            if pilot is not None:
                pilot.reset(restarted)
    return torch.stack(obs).clone(), torch.stack(actions).clone(), torch.stack(starts).clone()  # usable by autograd


def update_normalization(actor: torch.nn.Module, critic: torch.nn.Module, obs: torch.Tensor) -> None:
    """Both models' observation normalisers take their running statistics from ``obs`` (..., obs_dim)."""
    flat = obs.reshape(-1, obs.shape[-1])
    for model in (actor, critic):
        model.update_normalization(TensorDict({"policy": flat}, batch_size=[len(flat)]))


def fit_actor(actor: torch.nn.Module, obs: torch.Tensor, actions: torch.Tensor, epochs: int, seed: int,
              batch_size: int = 4096, lr: float = 1e-3) -> float:
    """Fit ``actor``'s mean output to ``actions`` (mean squared error, Adam) and return the last epoch's MSE.

    The observation normaliser is left as it is: :func:`update_normalization` first, so that PPO continues with
    a normaliser that matches the fitted weights (:func:`imitate` does).
    """
    params = list(actor.mlp.parameters())
    optimizer = torch.optim.Adam(params, lr=lr, foreach=True)
    gen = torch.Generator().manual_seed(seed)
    loss_sum, batches = 0.0, 0
    for _ in range(epochs):
        order = torch.randperm(len(obs), generator=gen).to(obs.device)
        loss_sum, batches = 0.0, 0
        for first in range(0, len(obs), batch_size):
            idx = order[first:first + batch_size]
            mean = actor(TensorDict({"policy": obs[idx]}, batch_size=[len(idx)]))
            loss = torch.nn.functional.mse_loss(mean, actions[idx])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            loss_sum, batches = loss_sum + loss.item(), batches + 1
    return loss_sum / max(batches, 1)



def fit_recurrent_actor(actor: torch.nn.Module, obs: torch.Tensor, actions: torch.Tensor, starts: torch.Tensor,
                        epochs: int, seed: int, sequences: int = 256, window: int = 25, lr: float = 1e-3) -> float:
    """Fit a recurrent actor's (rsl-rl ``RNNModel``, GRU) mean output to ``actions`` along the demonstrated
    sequences and return the last epoch's MSE.

    Args:
        obs, actions, starts: ``apf_sequences``'s output, (T, B, obs_dim), (T, B, 3), (T, B).
        sequences: sequences per minibatch; window: time steps per truncated-backpropagation window.

    The observation normaliser is left as it is, as in :func:`fit_actor`.
    """
    steps, count, obs_dim = obs.shape
    gru = actor.rnn.rnn
    if not isinstance(gru, torch.nn.GRU):
        raise TypeError(f"the recurrent imitation fit takes a GRU actor, got {type(gru).__name__}")
    optimizer = torch.optim.Adam(list(gru.parameters()) + list(actor.mlp.parameters()), lr=lr,
                                 foreach=True)
    gen = torch.Generator().manual_seed(seed)
    keep = (~starts).to(obs.dtype).unsqueeze(-1)  # (T, B, 1): 0 where the GRU state restarts
    loss_sum, batches = 0.0, 0
    for _ in range(epochs):
        order = torch.randperm(count, generator=gen).to(obs.device)
        loss_sum, batches = 0.0, 0
        for first in range(0, count, sequences):
            idx = order[first:first + sequences]
            x, carry, target = actor.obs_normalizer(obs[:, idx]), keep[:, idx], actions[:, idx]
            hidden = torch.zeros(gru.num_layers, len(idx), gru.hidden_size, dtype=obs.dtype, device=obs.device)
            for t0 in range(0, steps, window):
                latents = []
                for t in range(t0, min(t0 + window, steps)):
                    out, hidden = gru(x[t:t + 1], hidden * carry[t])
                    latents.append(out[0])
                mean = actor.mlp(torch.stack(latents))
                if actor.distribution is not None:  # as the actor's deterministic (mean) output
                    mean = actor.distribution.deterministic_output(mean)
                loss = torch.nn.functional.mse_loss(mean, target[t0:t0 + window])
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
                hidden = hidden.detach()
                loss_sum, batches = loss_sum + loss.item(), batches + 1
    return loss_sum / max(batches, 1)


def imitate(cfg: TrainConfig, actor: torch.nn.Module, critic: torch.nn.Module,
            demonstrations: Demonstrations | Callable[[], Demonstrations], seed: int,
            on_fit: Callable[[int, float], None] | None = None, checkpoint_dir: Path | None = None,
            on_resume: Callable[[int], None] | None = None) -> dict:
    """Fit ``actor`` to the APF's ``demonstrations`` (:func:`apf_sequences`, or a function that makes them), then run
    ``chain.imitation_rounds`` DAgger rounds (:func:`policy_sequences`, each continuing the fit on everything
    gathered so far for ``chain.imitation_round_epochs``). A recurrent actor is fitted along the sequences, a
    feed-forward one on their single steps. ``on_fit(round, mse)`` is called after each fit (round 0: the APF's
    demonstrations alone). Returns what ``imitation.json`` records: samples, epochs, the fit and each round's mse.

    With ``checkpoint_dir``, each round's data (``part{k}.pt``) and the models after each fit (``fit{k}.pt``: both
    models' weights and normalisers, the mse so far) are written there, and a call that finds them goes on after
    the last fit it finds, as if never stopped: every fit and round is seeded by its index alone. After the last
    fit only its ``fit{K}.pt`` stays. A killed run loses at most the round in progress. ``on_resume(round)`` is called
    where a call goes on after a fit it found."""
    chain = cfg.chain
    recurrent = bool(getattr(actor, "is_recurrent", False))

    def fit(data: Demonstrations, epochs: int, fit_seed: int) -> float:
        obs, actions, starts = data
        if recurrent:
            return fit_recurrent_actor(actor, obs, actions, starts, epochs, seed=fit_seed)
        return fit_actor(actor, obs.reshape(-1, obs.shape[-1]), actions.reshape(-1, 3), epochs, seed=fit_seed)

    store = _RoundStore(checkpoint_dir, chain.imitation_rounds)
    done, mse, samples, gathered = store.resume(actor, critic)
    if done >= 0 and on_resume is not None:
        on_resume(done)
    if done < 0:
        demo = demonstrations() if callable(demonstrations) else demonstrations
        store.save_part(0, demo)
        update_normalization(actor, critic, demo[0])
        mse, samples, gathered = [fit(demo, chain.imitation_epochs, seed)], [demo[0].shape[:2].numel()], [demo]
        store.save_fit(0, actor, critic, mse, samples)
        if on_fit is not None:
            on_fit(0, mse[-1])
    for k in range(max(done, 0) + 1, chain.imitation_rounds + 1):
        steps, columns = gathered[0][0].shape[:2]
        new = policy_sequences(cfg, actor, columns // cfg.env.num_uavs, steps, seed=seed + 7_919 * k)
        store.save_part(k, new)
        update_normalization(actor, critic, new[0])  # every sample enters the statistics once
        gathered.append(new)
        samples.append(new[0].shape[:2].numel())
        data = tuple(torch.cat(part, dim=1) for part in zip(*gathered, strict=True))
        mse.append(fit(data, chain.imitation_round_epochs, seed + k))
        store.save_fit(k, actor, critic, mse, samples)
        if on_fit is not None:
            on_fit(k, mse[-1])
    store.finish()
    return {"samples": sum(samples), "epochs": chain.imitation_epochs, "mse": mse[-1],
            "fit": "sequences" if recurrent else "steps", "rounds": chain.imitation_rounds, "round_mse": mse,
            **({"resumed_after_fit": done} if done >= 0 else {})}


class _RoundStore:
    """The files of :func:`imitate`'s ``checkpoint_dir`` (none where it is None); each written under a temporary
    name and renamed, so a file that is there is whole."""

    def __init__(self, path: Path | None, rounds: int):
        self.path, self.rounds = (None if path is None else Path(path)), rounds

    def _save(self, name: str, obj) -> None:
        if self.path is None:
            return
        self.path.mkdir(parents=True, exist_ok=True)
        save_atomic(obj, self.path / name)

    def save_part(self, k: int, data: Demonstrations) -> None:
        self._save(f"part{k}.pt", tuple(data))

    def save_fit(self, k: int, actor: torch.nn.Module, critic: torch.nn.Module, mse: list[float],
                 samples: list[int]) -> None:
        self._save(f"fit{k}.pt", {"round": k, "rounds": self.rounds, "actor": actor.state_dict(),
                                  "critic": critic.state_dict(), "mse": list(mse), "samples": samples})

    def resume(self, actor: torch.nn.Module, critic: torch.nn.Module
               ) -> tuple[int, list[float], list[int], list[Demonstrations]]:
        """Load the last fit found into the models: (its round, the mse so far, each round's samples, the data it
        was fitted on), or (-1, [], [], []) where there is none. After the last round's fit nothing is fitted, so
        its data are not read (nor kept)."""
        if self.path is None or not self.path.is_dir():
            return -1, [], [], []
        fits = sorted((int(f.stem[3:]), f) for f in self.path.glob("fit*.pt") if f.stem[3:].isdigit())
        for k, path in reversed(fits):
            if k > self.rounds:
                continue
            parts = [self.path / f"part{j}.pt" for j in range(k + 1)]
            if k < self.rounds and not all(p.is_file() for p in parts):
                continue
            state = torch.load(path, weights_only=True)
            actor.load_state_dict(state["actor"])
            critic.load_state_dict(state["critic"])
            gathered = [] if k == self.rounds else [torch.load(p, weights_only=True) for p in parts]
            return k, list(state["mse"]), list(state["samples"]), gathered
        return -1, [], [], []

    def finish(self) -> None:
        """Keep the last fit alone (a run killed before its stage ends loads it instead of fitting again)."""
        if self.path is None:
            return
        for f in self.path.glob("*.pt"):
            if f.name != f"fit{self.rounds}.pt":
                f.unlink()


class Anchor:
    """Imitation during PPO (``chain.anchor_lr``, ours): after every PPO update, least-squares steps of the actor's
    mean toward the teacher's actions on the states of that update's rollout.

    The teacher (an APF stepped along the learners' own flight, so that its escape state follows what they did:
    :class:`formation.learner_env.LearnerVecEnv`'s ``teacher``) labels every state the learners visit, so these are
    DAgger's labels on PPO's own samples. The steps have their own Adam, whose learning rate ``rate(iteration)``
    gives (0: the step is skipped, PPO alone); they move the mean's network only (and a recurrent actor's GRU), not
    PPO's std, and none is taken while the actor is frozen (``chain.critic_warmup``). A resumed stage restarts this
    Adam's moments. A feed-forward actor takes shuffled mini-batches of single steps; a recurrent one takes rsl-rl's
    own recurrent mini-batches (whole rollout trajectories from their stored hidden states, as its PPO update does).

    Args:
        actor: rsl-rl's actor (``MLPModel``, or ``RNNModel`` with a GRU).
        venv: the learners' VecEnv, with a teacher.
        num_mini_batches, epochs: mini-batches per pass and passes over each rollout.
        rate: the learning rate at a stage iteration (0-based).
        seed: seeds the feed-forward mini-batch order.
        start_iteration: the stage iteration of the first update (a resumed stage's first).
    """

    def __init__(self, actor: torch.nn.Module, venv, num_mini_batches: int, epochs: int,
                 rate: Callable[[int], float], seed: int, start_iteration: int = 0):
        self.actor, self.venv, self.rate = actor, venv, rate
        self.num_mini_batches, self.epochs = num_mini_batches, epochs
        self.recurrent = bool(getattr(actor, "is_recurrent", False))
        self.params = list(actor.mlp.parameters()) + (list(actor.rnn.parameters()) if self.recurrent else [])
        self.optimizer = torch.optim.Adam(self.params, lr=1e-3, foreach=True)
        self.gen = torch.Generator().manual_seed(seed)
        self.iteration = start_iteration
        self.last: dict[str, float] = {"anchor_lr": 0.0}
        """What the last step did: its learning rate, and its mean squared error where it ran."""

    def pairs(self, storage, labels: torch.Tensor):
        """The mini-batches of one pass: (the actor's mean on them, their labels). ``storage``: rsl-rl's rollout
        storage of the update, ``labels``: (steps, envs, 3) in its order."""
        steps, envs = labels.shape[:2]
        if self.recurrent:
            batches = storage.recurrent_mini_batch_generator(self.num_mini_batches, 1)
            for k, batch in enumerate(batches):
                mean = self.actor(batch.observations, masks=batch.masks, hidden_state=batch.hidden_states[0])
                yield mean, labels[:, k * envs // self.num_mini_batches:(k + 1) * envs // self.num_mini_batches]
            return
        observations, flat = storage.observations.flatten(0, 1), labels.flatten(0, 1)
        n = len(flat)
        order = torch.randperm(n, generator=self.gen).to(labels.device)
        for k in range(self.num_mini_batches):
            idx = order[k * n // self.num_mini_batches:(k + 1) * n // self.num_mini_batches]
            yield self.actor(observations[idx]), flat[idx]

    def step(self, storage) -> dict[str, float]:
        """One anchor step on the rollout in rsl-rl's ``storage`` (after its update, which leaves the data in
        place); returns what it did (``anchor_lr``, and ``anchor_mse`` in (m/s)^2 where it ran)."""
        labels = self.venv.take_labels()
        if labels.shape[:2] != storage.observations.batch_size[:2]:
            raise RuntimeError(f"teacher labels {tuple(labels.shape[:2])} for a rollout of "
                               f"{tuple(storage.observations.batch_size[:2])} (steps, envs)")
        lr = self.rate(self.iteration)
        self.iteration += 1
        self.last = {"anchor_lr": lr}
        if lr <= 0 or not self.params[0].requires_grad:
            return self.last
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        loss_sum = 0.0
        for _ in range(self.epochs):
            loss_sum = 0.0
            for mean, target in self.pairs(storage, labels):
                loss = torch.nn.functional.mse_loss(mean, target)
                self.optimizer.zero_grad()
                loss.backward()
                self.optimizer.step()
                loss_sum += loss.item()
        self.last["anchor_mse"] = loss_sum / self.num_mini_batches
        return self.last
