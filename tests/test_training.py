"""The learner's VecEnv, batched frozen policies, and a tiny chain trained, killed, resumed and evaluated."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf
from rsl_rl.models import MLPModel, RNNModel
from tensordict import TensorDict

from formation.apf import APF
from formation.chain import StageRunner, gather_once_mini_batches, plan_stages, train_cfg_dict
from formation.config import APFConfig, EnvConfig, HeuristicConfig, PPOConfig, RewardConfig, TrainConfig
from formation.controllers import Pilots
from formation.learner_env import LearnerVecEnv
from formation.policies import FrozenPolicies, load_policy, policy_forward, policy_from_actor, save_policy
from formation.sim import ForestSim

ROOT = Path(__file__).resolve().parent.parent
TINY = ["env.num_uavs=3", "chain.order=[1,0]", "chain.rounds=1", "chain.steps_per_stage=1024", "ppo.num_envs=32",
        "ppo.num_steps_per_env=8", "ppo.save_interval=1", "chain.stage_eval_episodes=4", "eval.episodes=6",
        "eval.batch_size=6", "env.max_steps=60", "eval.progress=false", "sim.compile=off"]


def make_actor(obs_dim: int, normalize: bool, rnn_hidden_dim: int = 0) -> MLPModel:
    obs = TensorDict({"policy": torch.zeros(4, obs_dim)}, batch_size=[4])
    cfg = train_cfg_dict(PPOConfig(obs_normalization=normalize, rnn_hidden_dim=rnn_hidden_dim))["actor"]
    memory = {k: cfg[k] for k in ("rnn_type", "rnn_hidden_dim", "rnn_num_layers") if k in cfg}
    actor = (RNNModel if memory else MLPModel)(obs, {"actor": ["policy"]}, "actor", 3, hidden_dims=cfg["hidden_dims"],
                                               activation=cfg["activation"], obs_normalization=normalize,
                                               distribution_cfg=cfg["distribution_cfg"], **memory)
    if normalize:
        actor.obs_normalizer.update(torch.randn(64, obs_dim) * 3 + 1)
    return actor


def test_frozen_policies_in_one_batched_call_equal_each_policy_alone():
    torch.manual_seed(0)
    actors = [make_actor(33, normalize=(i % 2 == 0)) for i in range(4)]
    policies = {u: policy_from_actor(a, "relu") for u, a in zip([0, 2, 5, 7], actors, strict=True)}
    frozen = FrozenPolicies(policies, "cpu")
    obs = torch.randn(4, 50, 33)
    batched = frozen.forward(obs)
    for p, (u, policy) in enumerate(sorted(policies.items())):
        alone = policy_forward(policy, obs[p])
        with torch.no_grad():
            rsl = actors[[0, 2, 5, 7].index(u)](TensorDict({"policy": obs[p]}, batch_size=[50]))
        torch.testing.assert_close(batched[p], alone, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(alone, rsl, atol=1e-5, rtol=1e-5)


def test_a_frozen_policys_actions_do_not_depend_on_its_place_in_the_batched_call():
    """The products (``W x^T``) run on envs padded to a multiple of 4: a policy's actions are the same bits wherever
    it stands among the stacked policies, at any number of envs (an ensemble of a run with itself flies as the run
    alone)."""
    torch.manual_seed(3)
    policies = {u: policy_from_actor(make_actor(33, normalize=(u % 2 == 0)), "relu") for u in range(9)}
    alone = FrozenPolicies(policies, "cpu")
    twice = FrozenPolicies({u: policies[u % 9] for u in range(18)}, "cpu")  # as an ensemble of a run with itself
    for envs in (1, 5, 50, 101, 1024):
        obs = torch.randn(9, envs, 33) * 2
        with torch.inference_mode():
            one, two = alone.forward(obs), twice.forward(obs.repeat(2, 1, 1))
        assert torch.equal(one, two[:9]) and torch.equal(one, two[9:]), envs


def test_recurrent_frozen_policies_keep_a_hidden_state_per_env_and_forget_it_on_reset(tmp_path):
    torch.manual_seed(1)
    actors = [make_actor(33, normalize=(i == 0), rnn_hidden_dim=16) for i in range(3)]
    uavs = [1, 4, 6]
    policies = {u: policy_from_actor(a, "relu") for u, a in zip(uavs, actors, strict=True)}
    save_policy(policies[4], tmp_path / "p.pt")
    assert load_policy(tmp_path / "p.pt", obs_dim=33)["gru"]["weight_hh"].shape == (48, 16)
    frozen = FrozenPolicies(policies, "cpu")
    mlp = policy_from_actor(make_actor(33, True), "relu")
    with pytest.raises(ValueError, match="one architecture"):
        FrozenPolicies({0: mlp, 1: policies[1]}, "cpu")
    envs, hidden = 20, [None] * 3
    with torch.inference_mode():
        for t in range(6):
            obs = torch.randn(3, envs, 33)
            batched = frozen.forward(obs)
            for p, actor in enumerate(actors):
                alone, hidden[p] = policy_forward(policies[uavs[p]], obs[p], hidden[p])
                rsl = actor(TensorDict({"policy": obs[p]}, batch_size=[envs]))
                torch.testing.assert_close(batched[p], alone, atol=1e-5, rtol=1e-5)
                torch.testing.assert_close(alone, rsl, atol=1e-5, rtol=1e-5)
            if t == 2:  # envs 3 and 7 end their episodes: every policy forgets them, the others remember
                dones = torch.zeros(envs, dtype=torch.long)
                dones[[3, 7]] = 1
                frozen.reset(dones.nonzero().squeeze(-1))
                for p, actor in enumerate(actors):
                    actor.reset(dones)
                    hidden[p] = hidden[p].clone()
                    hidden[p][[3, 7]] = 0.0
                assert (frozen.hidden[:, [3, 7]] == 0).all() and (frozen.hidden[:, 0] != 0).all()


def test_an_ensemble_flies_the_mean_of_its_members_actions_each_with_its_own_memory():
    """``EnsemblePolicies`` (``runners/evaluate.py ensemble=[...]``): each UAV's action is the mean of its K policies'
    mean actions, each policy keeping its own hidden state through steps and resets, in one batched pass."""
    from formation.policies import EnsemblePolicies

    torch.manual_seed(2)
    uavs, envs = [0, 2], 12
    members = [{u: policy_from_actor(make_actor(33, normalize=True, rnn_hidden_dim=8), "relu") for u in uavs}
               for _ in range(3)]
    ensemble = EnsemblePolicies(members, "cpu")
    sim = ForestSim(EnvConfig(num_uavs=3), RewardConfig(), num_envs=envs, seed=0)
    sim.reset()
    hidden = {(k, u): None for k in range(3) for u in uavs}
    with torch.inference_mode():
        for t in range(5):
            acted = ensemble.act(sim)
            assert (acted[:, 1] == 0).all()  # UAV 1 has no policy here
            for u in uavs:
                each = []
                for k, member in enumerate(members):
                    out, hidden[k, u] = policy_forward(member[u], sim.obs[:, u], hidden[k, u])
                    each.append(out)
                torch.testing.assert_close(acted[:, u], torch.stack(each).mean(0), atol=1e-5, rtol=1e-5)
            if t == 1:
                ensemble.reset(torch.tensor([4]))
                for key in hidden:
                    hidden[key] = hidden[key].clone()
                    hidden[key][4] = 0.0
            sim.step(acted.clamp(-0.4, 0.4))
    with pytest.raises(ValueError, match="same UAVs"):
        EnsemblePolicies([members[0], {0: members[1][0]}], "cpu")


def test_policy_files_load_safely_and_reject_the_wrong_task(tmp_path):
    policy = policy_from_actor(make_actor(33, True), "relu")
    save_policy(policy, tmp_path / "p.pt")
    loaded = load_policy(tmp_path / "p.pt", obs_dim=33)
    torch.testing.assert_close(loaded["weights"][0], policy["weights"][0])
    from formation.policies import PolicyError

    with pytest.raises(PolicyError, match="33-dim"):
        load_policy(tmp_path / "p.pt", obs_dim=21)
    (tmp_path / "cut.pt").write_bytes((tmp_path / "p.pt").read_bytes()[:300])
    with pytest.raises(PolicyError, match="unreadable"):
        load_policy(tmp_path / "cut.pt")
    with pytest.raises(PolicyError, match="does not exist"):
        load_policy(tmp_path / "none.pt")


def test_learner_vecenv_speaks_rsl_rl():
    env, reward = EnvConfig(num_uavs=3, max_steps=5), RewardConfig()
    sim_envs = 8
    pilots = Pilots(3, APF(APFConfig(), env, sim_envs, 3, torch.device("cpu"))).assign(1, None)
    venv = LearnerVecEnv(env, reward, HeuristicConfig(), pilots, sim_envs)
    obs = venv.get_observations()
    assert obs["policy"].shape == (8, 33) and venv.num_envs == 8 and venv.num_actions == 3
    for _ in range(5):
        obs, rewards, dones, extras = venv.step(torch.zeros(8, 3))
    assert rewards.shape == (8,) and dones.shape == (8,) and extras["time_outs"].shape == (8,)
    assert dones.all() and extras["time_outs"].all()  # the 5-step limit, reported as time-outs
    assert {"/episode_reward/R_obs", "/metrics/success", "/termination/time_out"} <= set(extras["log"])
    assert (venv.episode_length_buf == 0).all()  # reset in place


@pytest.mark.parametrize("teammate_crash", ["terminal", "cutoff"])
def test_a_teammates_crash_cuts_the_other_learners_off_only_with_the_option(teammate_crash):
    env = EnvConfig(num_uavs=3)
    venv = LearnerVecEnv(env, RewardConfig(teammate_crash=teammate_crash), HeuristicConfig(), Pilots(3, None), 2)
    venv.sim.state.pos[0, 1, 2] = 0.12  # in env 0, UAV 1 dives into the ground; env 1 flies on
    venv.sim._refresh_obs()
    actions = torch.zeros(2, 3, 3)
    actions[0, 1, 2] = -0.4
    _, _, dones, extras = venv.step(actions.view(6, 3))
    assert dones.tolist() == [True, True, True, False, False, False]
    cut = teammate_crash == "cutoff"
    assert extras["time_outs"].tolist() == [cut, False, cut, False, False, False]  # never the one that crashed


def test_shared_learners_flatten_env_major():
    env = EnvConfig(num_uavs=3)
    pilots = Pilots(3, None)
    venv = LearnerVecEnv(env, RewardConfig(), HeuristicConfig(), pilots, 4)
    assert venv.num_envs == 12
    sim: ForestSim = venv.sim
    torch.testing.assert_close(venv.get_observations()["policy"].view(4, 3, -1), sim.obs)


def stage_with_rollout(ppo: PPOConfig) -> tuple[LearnerVecEnv, StageRunner]:
    """A 3-UAV stage (UAV 1 learns, the APF flies the others) on ``ppo.num_envs`` envs, one rollout in its storage."""
    env = EnvConfig(num_uavs=3, max_steps=20)
    pilots = Pilots(3, APF(APFConfig(), env, ppo.num_envs, 3, torch.device("cpu"))).assign(1, None)
    venv = LearnerVecEnv(env, RewardConfig(), HeuristicConfig(), pilots, ppo.num_envs)
    runner = StageRunner(venv, train_cfg_dict(ppo), None, "cpu")
    with torch.inference_mode():
        obs = venv.get_observations()
        for _ in range(ppo.num_steps_per_env):
            obs, rewards, dones, extras = venv.step(runner.alg.act(obs))
            runner.alg.process_env_step(obs, rewards, dones, extras)
        runner.alg.compute_returns(obs)
    return venv, runner


def test_gathered_once_mini_batches_equal_rsl_rls_own_and_the_runner_uses_them():
    ppo = PPOConfig(num_envs=16, num_steps_per_env=6, num_mini_batches=3, num_learning_epochs=2)
    venv, runner = stage_with_rollout(ppo)
    storage = runner.alg.storage
    assert storage.mini_batch_generator.__func__ is gather_once_mini_batches
    torch.manual_seed(3)
    ours = list(storage.mini_batch_generator(3, 2))
    torch.manual_seed(3)
    theirs = list(type(storage).mini_batch_generator(storage, 3, 2))
    assert len(ours) == len(theirs) == 6
    for a, b in zip(ours, theirs, strict=True):
        assert a is not b and a.observations.batch_size == b.observations.batch_size
        torch.testing.assert_close(a.observations["policy"], b.observations["policy"], rtol=0, atol=0)
        for name in ("actions", "values", "advantages", "returns", "old_actions_log_prob"):
            torch.testing.assert_close(getattr(a, name), getattr(b, name), rtol=0, atol=0)
        for p, q in zip(a.old_distribution_params, b.old_distribution_params, strict=True):
            torch.testing.assert_close(p, q, rtol=0, atol=0)
    assert not torch.equal(ours[0].actions, ours[1].actions)  # different mini-batches within an epoch
    runner.alg.update()  # and rsl-rl's update runs on them
    assert not runner.alg.use_mixed_precision
    ppo.mixed_precision = True
    assert StageRunner(venv, train_cfg_dict(ppo), None, "cpu").alg.use_mixed_precision  # the option reaches rsl-rl


def test_the_runners_multi_tensor_adam_steps_as_rsl_rls_own_and_survives_a_load(tmp_path):
    ppo = PPOConfig(num_envs=16, num_steps_per_env=6, num_mini_batches=3, num_learning_epochs=2)
    _, runner = stage_with_rollout(ppo)
    alg = runner.alg
    assert all(group["foreach"] for group in alg.optimizer.param_groups)
    start = {k: v.clone() for k, v in alg.actor.state_dict().items()}
    start_critic = {k: v.clone() for k, v in alg.critic.state_dict().items()}
    lr = alg.learning_rate
    after = {}
    for foreach in (True, False):
        alg.actor.load_state_dict(start)
        alg.critic.load_state_dict(start_critic)
        alg.optimizer.state.clear()
        alg.learning_rate = lr
        for group in alg.optimizer.param_groups:
            group["foreach"], group["lr"] = foreach, lr
        torch.manual_seed(5)
        for _ in range(2):  # the second update steps Adam with moments
            alg.update()
        after[foreach] = [p.detach().clone() for p in alg.optimizer.param_groups[0]["params"]]
    for a, b in zip(after[True], after[False], strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert any(not torch.equal(a, start[k]) for k, a in alg.actor.state_dict().items())  # the updates moved it
    runner.save(str(tmp_path / "model.pt"))  # saved with foreach off (set above), loaded: on again
    runner.load(str(tmp_path / "model.pt"))
    assert all(group["foreach"] for group in alg.optimizer.param_groups)


def test_heuristic_is_added_to_the_learner_action_before_clipping():
    env = EnvConfig(num_uavs=2)
    pilots = Pilots(2, None)
    with_h = LearnerVecEnv(env, RewardConfig(), HeuristicConfig(lam=0.05), pilots, 2)
    without = LearnerVecEnv(env, RewardConfig(), HeuristicConfig(schedule="off"), Pilots(2, None), 2)
    start = with_h.sim.state.pos.clone()
    with_h.step(torch.zeros(4, 3))
    without.step(torch.zeros(4, 3))
    moved = (with_h.sim.state.pos - start).norm(dim=-1)
    assert (moved > 0).all() and torch.equal(without.sim.state.pos, start)


def test_stage_plan():
    cfg = TrainConfig()
    stages = plan_stages(cfg)
    assert len(stages) == 9 * 4 and stages[0].uav == 4 and [s.uav for s in stages[:3]] == [4, 0, 1]
    assert stages[9].round == 1 and stages[9].uav == 4


def run(*args: str, cwd: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(ROOT / "runners" / "run.py"), *args], cwd=cwd,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)


def test_tiny_chain_trains_resumes_after_a_kill_and_evaluates(tmp_path):
    run_dir = tmp_path / "run"
    args = [*TINY, f"hydra.run.dir={run_dir}"]
    proc = run(*args, cwd=tmp_path)
    deadline = time.time() + 240
    state = run_dir / "state.json"
    while time.time() < deadline and proc.poll() is None:
        if state.exists() and json.loads(state.read_text())["finished"]:
            break
        time.sleep(0.2)
    assert proc.poll() is None, proc.communicate()[1][-2000:]
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    finished_at_kill = json.loads(state.read_text())["finished"]
    assert 1 <= len(finished_at_kill) < 4

    again = run(*args, cwd=tmp_path)
    _, err = again.communicate(timeout=300)
    assert again.returncode == 2 and "already holds a run" in err  # never clobbers without resume/overwrite

    resumed = run(*args, "resume=true", cwd=tmp_path)
    out, err = resumed.communicate(timeout=400)
    assert resumed.returncode == 0, err[-3000:]
    assert json.loads(state.read_text())["finished"] == [0, 1, 2, 3]
    rows = [json.loads(line) for line in (run_dir / "train.jsonl").read_text().splitlines()]
    assert {r["stage"] for r in rows} == {0, 1, 2, 3}
    assert {"stage", "uav", "round", "iteration", "learner_steps", "mean_reward", "R_obs", "success_rate",
            "wall_s", "steal"} <= set(rows[-1])
    assert all(r["steal"] is None or 0 <= r["steal"] <= 1 for r in rows)  # the hypervisor's share since the last row
    for name in ("ppo", "apf"):
        metrics = json.loads((run_dir / "eval" / name / "metrics.json").read_text())
        assert metrics["episodes"] == 6
    assert (run_dir / "export" / "uav0.pt").exists() and (run_dir / "export" / "uav1.onnx").exists()
    assert not (run_dir / "policies" / "uav2.pt").exists()  # not in chain.order: it flew the APF

    ev = subprocess.run([sys.executable, str(ROOT / "runners" / "evaluate.py"), "controller=ppo", f"run={run_dir}",
                         "eval.episodes=4", "eval.batch_size=4", "eval.seed=9", "eval.progress=false",
                         f"hydra.run.dir={tmp_path / 'ev'}"], capture_output=True, text=True, timeout=300,
                        cwd=tmp_path)
    assert ev.returncode == 0, ev.stderr[-2000:]
    assert json.loads((tmp_path / "ev" / "metrics.json").read_text())["episodes"] == 4


def test_resume_without_a_run_is_a_clear_error(tmp_path):
    proc = run(*TINY, "resume=true", f"hydra.run.dir={tmp_path / 'empty'}", cwd=tmp_path)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 2 and err.strip().startswith("error:") and "holds no run" in err


@pytest.mark.parametrize("mode", ["simultaneous_shared", "simultaneous_independent"])
def test_simultaneous_baselines_spend_the_chain_budget(mode, tmp_path):
    """And their heuristic follows its schedule as the chain's does: iteration i (1-based) of a stage's n flies
    at 1 - (i - 1) / n of lambda with ``linear_decay``."""
    from formation.chain import ChainTrainer

    cfg = TrainConfig()
    cfg.env.num_uavs, cfg.env.max_steps = 2, 30
    cfg.heuristic.schedule = "linear_decay"
    cfg.chain.mode, cfg.chain.rounds, cfg.chain.steps_per_stage, cfg.chain.stage_eval_episodes = mode, 0, 512, 0
    cfg.ppo.num_envs, cfg.ppo.num_steps_per_env = 16, 8
    chain_cfg = TrainConfig(env=cfg.env, chain=type(cfg.chain)(rounds=0, steps_per_stage=512), ppo=cfg.ppo)
    trainer = ChainTrainer(cfg, tmp_path / mode, progress=False)
    trainer.run()
    rows = [json.loads(line) for line in (tmp_path / mode / "train.jsonl").read_text().splitlines()]
    chain = ChainTrainer(chain_cfg, tmp_path / "chain", progress=False)
    assert rows[-1]["total_learner_steps"] == len(chain.stages) * chain.iterations * chain.samples_per_iteration
    assert set(trainer.policies()) == {0, 1}
    scales = [(r["iteration"], r["heuristic_scale"]) for r in rows]
    assert all(abs(s - (1 - (i - 1) / trainer.iterations)) < 1e-9 for i, s in scales) and trainer.iterations > 1, \
        scales


@pytest.mark.parametrize("mode", ["chain", "simultaneous_shared"])
def test_a_recurrent_chain_trains_flies_frozen_teammates_and_evaluates(mode, tmp_path):
    from formation.chain import ChainTrainer, make_frozen_pilots
    from formation.evaluate import run_episodes

    cfg = TrainConfig()
    cfg.env.num_uavs, cfg.env.max_steps = 2, 30
    cfg.chain.mode, cfg.chain.rounds, cfg.chain.steps_per_stage, cfg.chain.stage_eval_episodes = mode, 1, 256, 0
    cfg.ppo.num_envs, cfg.ppo.num_steps_per_env, cfg.ppo.rnn_hidden_dim = 16, 8, 8
    cfg.eval.episodes, cfg.eval.batch_size, cfg.eval.progress = 4, 4, False
    trainer = ChainTrainer(cfg, tmp_path / mode, progress=False)
    trainer.run()
    policies = trainer.policies()
    assert set(policies) == {0, 1} and all(p["gru"]["weight_hh"].shape == (24, 8) for p in policies.values())
    assert (tmp_path / mode / "export" / "uav0.pt").is_file() and (tmp_path / mode / "export" / "uav1.onnx").is_file()
    rows = run_episodes(cfg, make_frozen_pilots(cfg, policies))
    assert len(rows) == 4 and all(r["steps"] >= 1 for r in rows)


@pytest.mark.parametrize("memory", [0, 8])
def test_the_shared_policy_starts_from_the_apf_imitation_in_its_first_stage_only(tmp_path, memory):
    """``chain.imitation_steps`` with ``simultaneous_shared``: the shared actor is fitted to the APF before its
    first stage, and only then (later stages continue from it); a GRU actor along the demonstrated sequences."""
    from formation.chain import ChainTrainer

    cfg = TrainConfig()
    cfg.env.num_uavs, cfg.env.max_steps = 2, 30
    cfg.chain.mode, cfg.chain.rounds, cfg.chain.steps_per_stage, cfg.chain.stage_eval_episodes = \
        "simultaneous_shared", 0, 256, 0
    cfg.chain.imitation_steps, cfg.chain.imitation_epochs, cfg.chain.critic_warmup = 160, 5, 1
    cfg.ppo.num_envs, cfg.ppo.num_steps_per_env, cfg.ppo.rnn_hidden_dim = 16, 8, memory
    trainer = ChainTrainer(cfg, tmp_path / "run", progress=False)
    trainer.run()
    fitted = [json.loads((tmp_path / "run" / "stages" / s.name / "imitation.json").read_text())
              for s in trainer.stages if (tmp_path / "run" / "stages" / s.name / "imitation.json").exists()]
    assert len(fitted) == 1 and fitted[0]["samples"] == 16 * 10 * 2 and fitted[0]["mse"] < 0.05
    assert fitted[0]["fit"] == ("sequences" if memory else "steps")
    assert not (tmp_path / "run" / "stages" / trainer.stages[1].name / "imitation.json").exists()


def test_no_ppo_keeps_the_imitated_actor_as_the_policy(tmp_path):
    """``chain.steps_per_stage=0``: the run fits the shared actor and saves it with no PPO iteration; it equals the
    policy of the same run whose PPO iterations train only the critic (a frozen actor, no normaliser)."""
    from formation.chain import ChainTrainer

    policies = {}
    for steps in (0, 256):
        cfg = TrainConfig()
        cfg.env.num_uavs, cfg.env.max_steps = 2, 30
        cfg.chain.mode, cfg.chain.rounds, cfg.chain.steps_per_stage, cfg.chain.stage_eval_episodes = \
            "simultaneous_shared", 0, steps, 0
        cfg.chain.imitation_steps, cfg.chain.imitation_epochs, cfg.chain.critic_warmup = 160, 5, 100
        cfg.ppo.num_envs, cfg.ppo.num_steps_per_env = 16, 8
        trainer = ChainTrainer(cfg, tmp_path / str(steps), progress=False)
        assert len(trainer.stages) == (1 if steps == 0 else 2)  # without PPO only the stage that imitates
        trainer.stages = trainer.stages[:1]  # the imitated stage (the next one would train the actor)
        trainer.run()
        policies[steps] = trainer.policies()
        rows = (tmp_path / str(steps) / "train.jsonl")
        assert (not rows.exists()) if steps == 0 else len(rows.read_text().splitlines()) == trainer.iterations > 0
        kept = tmp_path / str(steps) / "stages" / trainer.stages[0].name / "imitation"
        assert [f.name for f in kept.iterdir()] == ["fit0.pt"]  # the fit's checkpoint, its data dropped
    assert set(policies[0]) == {0, 1}
    obs = torch.randn(64, 33)
    torch.testing.assert_close(policy_forward(policies[0][0], obs), policy_forward(policies[256][0], obs))


@pytest.mark.parametrize("freeze", [False, True])
def test_a_frozen_normalizer_keeps_the_imitation_fits_statistics_through_every_stage(tmp_path, freeze):
    """``ppo.freeze_normalizer``: the actor's normaliser has seen the demonstrations only, at the end of the first
    stage and of the last (a resumed or later stage sets the limit again); without it, PPO's rollouts enter it."""
    from formation.chain import ChainTrainer

    cfg = TrainConfig()
    cfg.env.num_uavs, cfg.env.max_steps = 2, 30
    cfg.chain.mode, cfg.chain.rounds, cfg.chain.steps_per_stage, cfg.chain.stage_eval_episodes = \
        "simultaneous_shared", 0, 256, 0
    cfg.chain.imitation_steps, cfg.chain.imitation_epochs, cfg.chain.critic_warmup = 160, 2, 1
    cfg.ppo.num_envs, cfg.ppo.num_steps_per_env = 16, 8
    cfg.ppo.obs_normalization, cfg.ppo.freeze_normalizer = True, freeze
    trainer = ChainTrainer(cfg, tmp_path / "run", progress=False)
    trainer.run()
    stages = tmp_path / "run" / "stages"
    samples = json.loads((stages / trainer.stages[0].name / "imitation.json").read_text())["samples"]
    counts = [int(torch.load(stages / s.name / "final.pt", weights_only=False)["actor_state_dict"]
                  ["obs_normalizer.count"]) for s in (trainer.stages[0], trainer.stages[-1])]
    assert len(trainer.stages) > 1
    if freeze:
        assert counts == [samples, samples]
    else:
        assert samples < counts[0] < counts[1]


def test_warm_start_begins_a_uav_from_the_policy_trained_before_it(tmp_path):
    from formation.chain import ChainTrainer

    cfg = TrainConfig()
    cfg.env.num_uavs, cfg.env.max_steps = 2, 30
    cfg.chain.rounds, cfg.chain.steps_per_stage, cfg.chain.stage_eval_episodes = 1, 256, 0
    cfg.ppo.num_envs, cfg.ppo.num_steps_per_env = 16, 8
    cold = ChainTrainer(cfg, tmp_path / "cold", progress=False)
    cfg.chain.warm_start = True
    warm = ChainTrainer(cfg, tmp_path / "warm", progress=False)
    warm.run()
    first, second, third = warm.stages[:3]  # first pass: two UAVs, then the first again (round 1)
    assert warm._previous_checkpoint(first) is None
    assert warm._previous_checkpoint(second) == tmp_path / "warm" / "stages" / first.name / "final.pt"
    assert warm._previous_checkpoint(warm.stages[2]).parent.name == first.name  # refinement: its own weights
    assert third.uav == first.uav and cold._previous_checkpoint(second) is None


def test_imitation_fits_the_apf_and_critic_warmup_freezes_only_the_actor():
    from formation.chain import ChainTrainer, StageRunner
    from formation.imitation import apf_sequences, fit_actor, update_normalization

    cfg = TrainConfig(env=EnvConfig(num_uavs=3, max_steps=40), ppo=PPOConfig(num_envs=8, num_steps_per_env=4,
                                                                                  obs_normalization=True))
    obs, actions, _ = apf_sequences(cfg, num_envs=8, steps=40, seed=3)
    assert obs.shape == (40, 8 * 3, 33) and actions.shape == (40, 8 * 3, 3)
    obs, actions = obs.reshape(-1, 33), actions.reshape(-1, 3)  # single steps, as the chain fits an MLP
    assert actions.abs().max() <= cfg.env.max_speed + 1e-6 and actions.abs().mean() > 0.05  # the APF flies

    pilots = Pilots(3, APF(APFConfig(), cfg.env, 8, 3, torch.device("cpu"))).assign(1, None)
    venv = LearnerVecEnv(cfg.env, cfg.reward, cfg.heuristic, pilots, 8)
    runner = StageRunner(venv, train_cfg_dict(cfg.ppo), None, "cpu")
    actor, critic = runner.alg.actor, runner.alg.critic
    td = TensorDict({"policy": obs}, batch_size=[len(obs)])
    before = torch.nn.functional.mse_loss(actor(td), actions).item()
    update_normalization(actor, critic, obs)
    after = fit_actor(actor, obs, actions, epochs=40, seed=0, batch_size=256)
    assert after < before / 4, (before, after)  # the actor's mean now imitates the APF
    torch.testing.assert_close(actor.obs_normalizer.mean.view(-1), obs.mean(0), atol=1e-4, rtol=1e-4)

    actor_w = [p.clone() for p in actor.parameters()]
    critic_w = [p.clone() for p in critic.parameters()]
    lr = runner.alg.learning_rate
    ChainTrainer._start_critic_warmup(runner)
    runner.learn(2)
    assert all(torch.equal(a, b) for a, b in zip(actor_w, actor.parameters(), strict=True))
    assert not all(torch.equal(a, b) for a, b in zip(critic_w, critic.parameters(), strict=True))
    ChainTrainer._end_critic_warmup(runner)
    assert runner.alg.learning_rate == lr and all(g["lr"] == lr for g in runner.alg.optimizer.param_groups)
    runner.learn(1)
    assert not all(torch.equal(a, b) for a, b in zip(actor_w, actor.parameters(), strict=True))


def test_a_recurrent_actor_is_fitted_along_apf_sequences_that_restart_with_each_episode():
    """The GRU fit restarts the memory where an episode starts, as rollouts and the frozen policy do: the frozen
    policy, stepped along the demonstrations with its state zeroed at each start, reproduces the fitted error."""
    from formation.imitation import apf_sequences, fit_recurrent_actor, update_normalization

    torch.manual_seed(0)
    cfg = TrainConfig(env=EnvConfig(num_uavs=3, max_steps=6), ppo=PPOConfig(num_envs=8, num_steps_per_env=4,
                                                                                 obs_normalization=True,
                                                                                 rnn_hidden_dim=16))
    obs, actions, starts = apf_sequences(cfg, num_envs=8, steps=36, seed=3)
    assert obs.shape == (36, 24, 33) and actions.shape == (36, 24, 3) and starts.shape == (36, 24)
    assert starts[0].all() and starts.view(36, 8, 3).float().std(-1).max() == 0  # an env's UAVs restart together
    every_sixth = torch.arange(36) % 6 == 0  # 6-step episodes time out; an early collision shifts an env's starts
    assert starts[every_sixth].float().mean() > 0.8 and starts[~every_sixth].float().mean() < 1 / 12

    pilots = Pilots(3, APF(APFConfig(), cfg.env, 8, 3, torch.device("cpu"))).assign(1, None)
    runner = StageRunner(LearnerVecEnv(cfg.env, cfg.reward, cfg.heuristic, pilots, 8), train_cfg_dict(cfg.ppo),
                         None, "cpu")

    def frozen_mse() -> float:
        policy = policy_from_actor(runner.alg.actor, cfg.ppo.activation)
        hidden, predicted = torch.zeros(24, 16), []
        for t in range(36):
            act, hidden = policy_forward(policy, obs[t], hidden * (~starts[t]).unsqueeze(-1))
            predicted.append(act)
        return torch.nn.functional.mse_loss(torch.stack(predicted), actions).item()

    before = frozen_mse()
    update_normalization(runner.alg.actor, runner.alg.critic, obs)
    fitted = fit_recurrent_actor(runner.alg.actor, obs, actions, starts, epochs=60, seed=0,
                                 sequences=8, window=5)
    after = frozen_mse()
    assert after < before / 4, (before, after)
    assert after < 1.5 * fitted, (after, fitted)  # the fit saw the memory the deployed policy has
    torch.testing.assert_close(runner.alg.critic.obs_normalizer.mean.view(-1), obs.reshape(-1, 33).mean(0),
                               atol=1e-4, rtol=1e-4)


def test_dagger_rounds_fly_the_fitted_actor_and_label_its_own_states_with_the_apf_that_follows_the_flight():
    """``policy_sequences``: the actor flies every UAV and each state it visits carries the action of an APF stepped
    along the same flight (its escape state included); ``imitate`` then fits on the APF's and the actor's samples."""
    from formation.imitation import apf_sequences, imitate, policy_sequences

    torch.manual_seed(0)
    cfg = TrainConfig(env=EnvConfig(num_uavs=3, max_steps=30), ppo=PPOConfig(num_envs=4, num_steps_per_env=4,
                                                                                  obs_normalization=True))
    cfg.apf.escape_window = 8  # so that the APF's escape mode starts within the short episodes
    pilots = Pilots(3, APF(cfg.apf, cfg.env, 4, 3, torch.device("cpu"))).assign(1, None)
    runner = StageRunner(LearnerVecEnv(cfg.env, cfg.reward, cfg.heuristic, pilots, 4), train_cfg_dict(cfg.ppo),
                         None, "cpu")
    actor = runner.alg.actor
    demo = apf_sequences(cfg, num_envs=4, steps=40, seed=3)
    obs, labels, starts = policy_sequences(cfg, actor, num_envs=4, steps=40, seed=3)
    assert torch.equal(obs[0], demo[0][0]) and torch.equal(labels[0], demo[1][0])  # the same episodes start
    assert not torch.allclose(obs[10], demo[0][10])  # then the untrained actor flies elsewhere than the APF

    # the reference: the same episodes flown by the per-policy forward pass, an APF following them
    policy = policy_from_actor(actor, cfg.ppo.activation)
    sim = ForestSim(cfg.env, cfg.reward, 4, split="train", seed=3, auto_reset=True)
    apf, fresh_differs = APF(cfg.apf, cfg.env, 4, 3, torch.device("cpu")), False
    for t in range(40):
        torch.testing.assert_close(obs[t], sim.obs.reshape(-1, 33))
        label = apf.act(sim)
        torch.testing.assert_close(labels[t], label.reshape(-1, 3))
        fresh = APF(cfg.apf, cfg.env, 4, 3, torch.device("cpu")).act(sim)  # no memory of the flight
        fresh_differs |= not torch.allclose(fresh, label)
        before = sim.state.episode.clone()
        sim.step(policy_forward(policy, sim.obs.reshape(-1, 33)).view(4, 3, 3))
        apf.reset((sim.state.episode != before).nonzero().squeeze(-1))
    assert fresh_differs  # some labels come from the escape mode the flight put the APF in
    assert starts[0].all() and starts[30].all() and not starts[1:30].any()  # 30-step episodes restart together

    cfg.chain.imitation_epochs, cfg.chain.imitation_rounds, cfg.chain.imitation_round_epochs = 20, 2, 10
    td = TensorDict({"policy": obs.reshape(-1, 33)}, batch_size=[len(obs) * 12])
    before = torch.nn.functional.mse_loss(actor(td), labels.reshape(-1, 3)).item()
    fitted = imitate(cfg, actor, runner.alg.critic, demo, seed=0)
    assert fitted["rounds"] == 2 and len(fitted["round_mse"]) == 3 and fitted["samples"] == 3 * 40 * 12
    after = torch.nn.functional.mse_loss(actor(td), labels.reshape(-1, 3)).item()
    assert after < before / 2, (before, after)  # the APF's actions off its own paths (no fit saw these states)
    for model in (actor, runner.alg.critic):  # every gathered sample entered the statistics once
        assert int(model.obs_normalizer.count) == fitted["samples"]


def test_dagger_rounds_killed_after_a_fit_go_on_from_its_checkpoint_as_if_never_stopped(tmp_path):
    """``imitate(checkpoint_dir=...)``: a run stopped after fit 1 of 3 and called again loads that fit and its data
    and ends with the uninterrupted run's weights, normalisers and figures; only the last fit's file stays."""
    from formation.imitation import apf_sequences, imitate

    cfg = TrainConfig(env=EnvConfig(num_uavs=3, max_steps=12), ppo=PPOConfig(num_envs=4, num_steps_per_env=4,
                                                                                  obs_normalization=True,
                                                                                  rnn_hidden_dim=8))
    cfg.chain.imitation_epochs, cfg.chain.imitation_rounds, cfg.chain.imitation_round_epochs = 3, 3, 2
    demo = apf_sequences(cfg, num_envs=4, steps=20, seed=3)

    def models():
        torch.manual_seed(0)
        pilots = Pilots(3, APF(cfg.apf, cfg.env, 4, 3, torch.device("cpu"))).assign(1, None)
        runner = StageRunner(LearnerVecEnv(cfg.env, cfg.reward, cfg.heuristic, pilots, 4),
                             train_cfg_dict(cfg.ppo), None, "cpu")
        return runner.alg.actor, runner.alg.critic

    actor, critic = models()
    whole = imitate(cfg, actor, critic, demo, seed=5, checkpoint_dir=tmp_path / "whole")
    assert sorted(f.name for f in (tmp_path / "whole").iterdir()) == ["fit3.pt"]

    class Killed(Exception):
        pass

    def kill_after_fit_1(k: int, mse: float) -> None:
        if k == 1:
            raise Killed

    stopped, made = models(), []
    with pytest.raises(Killed):
        imitate(cfg, *stopped, demo, seed=5, on_fit=kill_after_fit_1, checkpoint_dir=tmp_path / "run")
    assert sorted(f.name for f in (tmp_path / "run").iterdir()) == ["fit0.pt", "fit1.pt", "part0.pt", "part1.pt"]
    resumed_actor, resumed_critic = models()  # a fresh process: new models, the demonstrations not made again
    fits, resumes = [], []
    again = imitate(cfg, resumed_actor, resumed_critic, lambda: made.append(1) or demo, seed=5,
                    on_fit=lambda k, mse: fits.append(k), checkpoint_dir=tmp_path / "run", on_resume=resumes.append)
    assert resumes == [1] and fits == [2, 3] and not made
    assert again.pop("resumed_after_fit") == 1 and again == whole
    for a, b in ((actor, resumed_actor), (critic, resumed_critic)):
        for (name, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
            assert torch.equal(x, y), name
    assert sorted(f.name for f in (tmp_path / "run").iterdir()) == ["fit3.pt"]
    finished = models()  # after the last fit nothing is fitted again: the models are loaded
    assert imitate(cfg, *finished, lambda: made.append(1) or demo, seed=5, checkpoint_dir=tmp_path / "run",
                   on_fit=lambda k, mse: fits.append(k))["round_mse"] == whole["round_mse"]
    assert fits == [2, 3] and not made
    assert torch.equal(finished[0].obs_normalizer.mean, actor.obs_normalizer.mean)


def test_selection_keeps_the_best_scoring_actor_of_a_stage_and_refines_from_it(tmp_path):
    """``chain.select_every``: scores at the stage start, every K iterations and at its end; the stage keeps the
    policy of the best score (the first of equal ones), and the UAV's next stage starts from it."""
    from formation.chain import ChainTrainer
    from formation.config import ChainConfig

    cfg = TrainConfig(env=EnvConfig(num_uavs=3, max_steps=40), ppo=PPOConfig(num_envs=32, num_steps_per_env=8),
                      chain=ChainConfig(order=[1, 0], rounds=1, steps_per_stage=1024, stage_eval_episodes=4,
                                        select_every=2))
    calls: list[tuple[int, dict]] = []
    scripted = {0: [0.1, 0.8, 0.3, 0.5], 2: [0.6, 0.2, 0.6, 0.0]}  # per stage: iterations 0, 2, 4, then stage end

    def stage_eval(policies: dict[int, dict], stage: int) -> dict:
        calls.append((stage, policies))
        scores = scripted.get(stage, [0.0] * 4)
        return {"success_rate": scores[sum(s == stage for s, _ in calls) - 1], "episodes": 4}

    ChainTrainer(cfg, tmp_path, progress=False, stage_eval=stage_eval).run()
    first = [p for s, p in calls if s == 0]
    assert len(first) == 4 and all(set(p) == {1} for p in first[:3])  # the learner alone (no other policy yet)
    record = json.loads((tmp_path / "stages" / "stage00_r0_uav1" / "selection.json").read_text())
    assert [r["iteration"] for r in record["scores"]] == [0, 2, 4] and record["best"]["iteration"] == 2

    def same(a: dict, b: dict) -> bool:
        return all(torch.equal(x, y) for x, y in zip(a["weights"] + a["biases"], b["weights"] + b["biases"],
                                                     strict=True))

    best = first[1][1]
    assert not same(best, first[0][1]) and not same(best, first[2][1])  # PPO moved the actor between scores
    assert same(first[3][1], best)  # the quick evaluation after the stage flew the kept policy
    refine = [p for s, p in calls if s == 2]
    assert same(refine[0][1], best)  # round 1 of UAV 1 starts from the kept weights
    assert set(refine[0]) == {0, 1}  # with UAV 0's policy as teammate
    record = json.loads((tmp_path / "stages" / "stage02_r1_uav1" / "selection.json").read_text())
    assert record["best"]["iteration"] == 0  # ties: the first (its start) stays
    assert same(load_policy(tmp_path / "policies" / "uav1.pt"), refine[0][1])


@pytest.mark.parametrize("margin, kept", [(0.0, 2), (0.65, 2), (0.7, 0)])
def test_selection_margin_keeps_the_best_unless_a_later_score_beats_it_by_more(tmp_path, margin, kept):
    """``chain.select_margin``: a later score replaces the best only when it is higher by more than the margin
    (0.8 against a start of 0.1: kept at 0.65, not at 0.7, where it is higher by exactly the margin)."""
    from formation.chain import ChainTrainer
    from formation.config import ChainConfig

    cfg = TrainConfig(env=EnvConfig(num_uavs=3, max_steps=40), ppo=PPOConfig(num_envs=32, num_steps_per_env=8),
                      chain=ChainConfig(order=[1], rounds=0, steps_per_stage=1024, stage_eval_episodes=4,
                                        select_every=2, select_margin=margin))
    scores = iter([0.1, 0.8, 0.3, 0.5])

    def stage_eval(policies: dict[int, dict], stage: int) -> dict:
        return {"success_rate": next(scores), "episodes": 4}

    ChainTrainer(cfg, tmp_path, progress=False, stage_eval=stage_eval).run()
    record = json.loads((tmp_path / "stages" / "stage00_r0_uav1" / "selection.json").read_text())
    assert record["best"]["iteration"] == kept


class _Counting:
    """A base controller that counts its calls and always asks for the same velocity."""

    name = "counting"

    def __init__(self, velocity: float):
        self.velocity, self.calls, self.resets = velocity, 0, 0

    def act(self, sim: ForestSim) -> torch.Tensor:
        self.calls += 1
        return torch.full((sim.num_envs, sim.num_uavs, 3), self.velocity)

    def reset(self, env_ids: torch.Tensor) -> None:
        self.resets += 1


def test_residual_pilots_add_the_base_once_to_every_uav_and_reset_it():
    from formation.controllers import Hover

    sim = ForestSim(EnvConfig(num_uavs=3), RewardConfig(), 4)
    base = _Counting(0.1)
    pilots = Pilots(3, base, base=base).assign(1, None).assign(2, Hover())
    external = torch.full((4, 1, 3), 0.05)
    actions = pilots.actions(sim, external)
    assert base.calls == 1  # a stateful base (the APF) advances once per step, though it also flies UAV 0
    torch.testing.assert_close(actions[:, 0], torch.full((4, 3), 0.1))   # the base alone
    torch.testing.assert_close(actions[:, 1], torch.full((4, 3), 0.15))  # learner + base
    torch.testing.assert_close(actions[:, 2], torch.full((4, 3), 0.1))   # hover (zero) + base
    assert pilots.names() == ["counting", "external+counting", "hover+counting"]
    pilots.reset(torch.tensor([0]))
    assert base.resets == 1
    plain = Pilots(3, base).assign(1, None)
    torch.testing.assert_close(plain.actions(sim, external)[:, 1], torch.full((4, 3), 0.05))


def test_observing_pilots_ask_the_base_once_per_state_and_show_its_action():
    sim = ForestSim(EnvConfig(num_uavs=3), RewardConfig(), 4)
    base = _Counting(0.1)
    pilots = Pilots(3, base, base=base, observe_base=True).assign(1, None)
    obs = pilots.observations(sim)
    assert obs.shape == (4, 3, 36) and base.calls == 1
    torch.testing.assert_close(obs[..., :33], sim.obs)
    torch.testing.assert_close(obs[..., 33:], torch.full((4, 3, 3), 0.1))
    pilots.observations(sim)
    actions = pilots.actions(sim, torch.full((4, 1, 3), 0.05))
    assert base.calls == 1  # observed twice and flown: one call, so the UAV flies on what its policy saw
    torch.testing.assert_close(actions[:, 1], torch.full((4, 3), 0.15))
    sim.step(actions)
    pilots.observations(sim)
    assert base.calls == 2  # a new state
    pilots.reset(torch.tensor([0]))
    pilots.actions(sim, torch.zeros(4, 1, 3))
    assert base.calls == 3 and base.resets == 1  # a reset changes the base's memory: asked again
    assert Pilots(3, base, base=base).observations(sim) is sim.obs
    with pytest.raises(ValueError, match="needs a base"):
        Pilots(3, base, observe_base=True)


class _CountingAPF(APF):
    """An APF that counts its calls."""

    calls = 0

    def act(self, sim: ForestSim) -> torch.Tensor:
        self.calls += 1
        return super().act(sim)


def test_an_escape_monitor_shows_the_escape_state_of_an_apf_stepped_once_per_state_along_the_flight():
    from formation.controllers import Hover

    env = EnvConfig(num_uavs=3)
    sim, twin = ForestSim(env, RewardConfig(), 4, seed=3), ForestSim(env, RewardConfig(), 4, seed=3)
    monitor, reference = APF(APFConfig(), env, 4, 3, sim.device), APF(APFConfig(), env, 4, 3, twin.device)
    pilots = Pilots(3, Hover(), monitor=monitor)
    seen = []
    for _ in range(30):  # hovering makes no progress: the monitor's escapes start at step 20
        obs = pilots.observations(sim)
        pilots.observations(sim)  # observed twice: the monitor still advances once for this state
        reference.act(twin)
        assert obs.shape == (4, 3, 36)
        torch.testing.assert_close(obs[..., :33], sim.obs)
        torch.testing.assert_close(obs[..., 33:], reference.escape_features())
        seen.append(obs[..., 33:])
        actions = pilots.actions(sim)
        torch.testing.assert_close(actions, torch.zeros(4, 3, 3))  # the monitor flies nothing
        sim.step(actions)
        twin.step(actions)
    assert not seen[0].any() and seen[-1][..., 0].abs().eq(1).all()  # every UAV escaping, turning one way
    assert ((seen[-1][..., 1] > 0) & (seen[-1][..., 1] < 1)).all()  # part of the escape's steps left
    pilots.reset(torch.tensor([0]))
    assert not monitor.escape_features()[0].any()  # a new episode: the monitor forgets
    with pytest.raises(ValueError, match="must report its escape state"):
        Pilots(3, Hover(), monitor=_Counting(0.1))


def test_a_residual_base_that_is_also_the_monitor_acts_once_per_state():
    env = EnvConfig(num_uavs=3)
    sim = ForestSim(env, RewardConfig(), 4, seed=3)
    base = _CountingAPF(APFConfig(), env, 4, 3, sim.device)
    pilots = Pilots(3, base, base=base, monitor=base).assign(1, None)
    obs = pilots.observations(sim)
    actions = pilots.actions(sim, torch.zeros(4, 1, 3))
    assert base.calls == 1 and obs.shape == (4, 3, 36)
    torch.testing.assert_close(actions[:, 1], pilots.base_actions(sim)[:, 1])  # the learner's zero on the base


def test_frozen_policies_that_observe_the_escape_state_fly_on_it_and_must_agree(tmp_path):
    from formation.chain import make_frozen_pilots
    from formation.policies import PolicyError

    torch.manual_seed(0)
    cfg = TrainConfig()
    cfg.env.num_uavs = 3
    sim = ForestSim(cfg.env, RewardConfig(), 5, seed=1)
    policy = policy_from_actor(make_actor(36, True), "relu") | {"observe_escape": True}
    pilots = make_frozen_pilots(cfg, {0: policy, 1: policy, 2: policy})(sim)
    reference = APF(cfg.apf, cfg.env, 5, 3, sim.device)
    for _ in range(3):
        actions = pilots.actions(sim)
        reference.act(sim)
        seen = torch.cat([sim.obs, reference.escape_features()], dim=-1)
        for u in range(3):
            torch.testing.assert_close(actions[:, u], policy_forward(policy, seen[:, u]))
        sim.step(actions)
    plain = policy_from_actor(make_actor(33, True), "relu")
    with pytest.raises(PolicyError, match="some policies observe the APF's escape state and some do not"):
        make_frozen_pilots(cfg, {0: policy, 1: plain})
    path = tmp_path / "p.pt"
    save_policy(policy, path)
    assert load_policy(path, 33)["observe_escape"]  # the task's 33, plus the escape state's 3
    save_policy(plain | {"observe_escape": True}, path)
    with pytest.raises(PolicyError, match=r"expects 33-dim observations, the task gives 33 \+ 3 \(the APF's escape"):
        load_policy(path, 33)


def test_imitation_data_that_observe_the_escape_state_end_with_it():
    from formation.imitation import apf_sequences

    cfg = TrainConfig()
    cfg.env.num_uavs, cfg.ppo.observe_escape = 3, True
    obs, actions, starts = apf_sequences(cfg, num_envs=4, steps=40, seed=5)
    assert obs.shape == (40, 12, 36) and actions.shape == (40, 12, 3)
    escape = obs[..., 33:]
    assert not escape[0].any()  # no escape at an episode's first step
    assert set(escape[..., 0].unique().tolist()) <= {-1.0, 0.0, 1.0} and set(escape[..., 2].unique().tolist()) <= {
        -1.0, 0.0, 1.0}
    assert ((escape[..., 1] >= 0) & (escape[..., 1] <= 1)).all()
    assert ((escape[..., 0] != 0) == (escape[..., 1] > 0)).all()  # a turn exactly while steps are left
    cfg.ppo.observe_escape = False
    plain = apf_sequences(cfg, num_envs=4, steps=40, seed=5)[0]
    torch.testing.assert_close(obs[..., :33], plain)  # the same flight: the monitor is the labelling APF


def test_delayed_residual_pilots_fly_the_base_alone_before_the_step_in_each_env():
    from formation.controllers import Hover

    sim = ForestSim(EnvConfig(num_uavs=3), RewardConfig(), 4)
    base = _Counting(0.1)
    pilots = Pilots(3, base, base=base, base_from_step=2).assign(1, None).assign(2, Hover())
    external = torch.full((4, 1, 3), 0.05)
    for _ in range(2):
        actions = pilots.actions(sim, external)
        torch.testing.assert_close(actions, torch.full((4, 3, 3), 0.1))  # steps 0 and 1: the base alone
        sim.step(actions)
    sim.reset(torch.tensor([1]))  # env 1 starts again at step 0, the others are at step 2
    actions = pilots.actions(sim, external)
    torch.testing.assert_close(actions[:, 1], torch.tensor([0.15, 0.1, 0.15, 0.15]).view(4, 1).expand(4, 3))
    torch.testing.assert_close(actions[:, [0, 2]], torch.full((4, 2, 3), 0.1))
    with pytest.raises(ValueError, match="needs a base"):
        Pilots(3, base, base_from_step=2)


def test_frozen_policies_that_observe_their_base_take_it_after_the_observation(tmp_path):
    from formation.policies import PolicyError

    torch.manual_seed(0)
    sim = ForestSim(EnvConfig(num_uavs=3), RewardConfig(), 5)
    sim.reset()
    base = _Counting(0.2)
    pilots = Pilots(3, base, base=base, observe_base=True)
    policy = policy_from_actor(make_actor(36, True), "relu") | {"base": "apf", "observe_base": True}
    frozen = FrozenPolicies({0: policy, 2: policy}, "cpu", observe=pilots.observations)
    pilots.assign([0, 2], frozen)
    seen = torch.cat([sim.obs, torch.full((5, 3, 3), 0.2)], dim=-1)
    actions = pilots.actions(sim)
    for u in (0, 2):
        torch.testing.assert_close(actions[:, u], policy_forward(policy, seen[:, u]) + 0.2)
    torch.testing.assert_close(actions[:, 1], torch.full((5, 3), 0.2))
    with pytest.raises(PolicyError, match="take 36-dim observations, they were given 33"):
        FrozenPolicies({0: policy}, "cpu").act(sim)
    path = tmp_path / "p.pt"
    save_policy(policy, path)
    assert load_policy(path, 33)["observe_base"]  # the task's 33, plus the base's 3
    save_policy({k: v for k, v in policy.items() if k != "observe_base"}, path)
    with pytest.raises(PolicyError, match="expects 36-dim observations, the task gives 33"):
        load_policy(path, 33)
    save_policy({k: v for k, v in policy.items() if k != "base"}, path)
    with pytest.raises(PolicyError, match="observes a base controller but records none"):
        load_policy(path, 33)


def test_zero_residual_policies_fly_the_apfs_episodes_exactly_and_bases_do_not_mix():
    from formation.chain import make_frozen_pilots, zero_last_layer
    from formation.evaluate import EpisodeHook, run_episodes
    from formation.policies import PolicyError

    cfg = TrainConfig()
    cfg.env.num_uavs, cfg.env.max_steps = 3, 80
    cfg.eval.episodes, cfg.eval.batch_size, cfg.eval.progress = 6, 6, False
    torch.manual_seed(0)
    actor = make_actor(33, True)
    zero_last_layer(actor)
    policy = policy_from_actor(actor, "relu") | {"base": "apf"}
    assert policy_forward(policy, torch.randn(16, 33)).abs().max() == 0
    apf = run_episodes(cfg, make_frozen_pilots(cfg, {}))
    residual = run_episodes(cfg, make_frozen_pilots(cfg, {u: policy for u in range(3)}))
    assert residual == apf
    without_base = run_episodes(cfg, make_frozen_pilots(cfg, {u: policy_from_actor(actor, "relu") for u in range(3)}))
    assert without_base != apf  # zero velocity: the same policy without its base hovers
    with pytest.raises(PolicyError, match="mix residual"):
        make_frozen_pilots(cfg, {0: policy, 1: policy_from_actor(actor, "relu")})
    observer = make_actor(36, True)
    zero_last_layer(observer)
    observing = policy_from_actor(observer, "relu") | {"base": "apf", "observe_base": True}
    assert run_episodes(cfg, make_frozen_pilots(cfg, {u: observing for u in range(3)})) == apf
    with pytest.raises(PolicyError, match="some policies observe"):
        make_frozen_pilots(cfg, {0: policy, 1: observing})
    # a correction that counts only from step T flies the APF's episodes up to T, and differs after it
    torch.manual_seed(1)
    acting = policy_from_actor(make_actor(33, True), "relu") | {"base": "apf"}
    early = run_episodes(cfg, make_frozen_pilots(cfg, {u: acting for u in range(3)}))
    assert early != apf
    late = {u: acting | {"residual_from_step": 80} for u in range(3)}  # at the time-out: never acts
    assert run_episodes(cfg, make_frozen_pilots(cfg, late)) == apf

    class Track(EpisodeHook):
        def start_batch(self, sim, pilots):
            self.pos = []

        def after_step(self, sim, result, live):
            self.pos.append(sim.state.pos.clone())

    flown = {}
    for name, policies in (("apf", {}), ("delayed", {u: acting | {"residual_from_step": 40} for u in range(3)})):
        flown[name] = Track()
        run_episodes(cfg, make_frozen_pilots(cfg, policies), flown[name])
    for step, (a, d) in enumerate(zip(flown["apf"].pos, flown["delayed"].pos, strict=True)):
        assert torch.equal(a, d) == (step < 40)  # step k's positions come from the action taken at state k
    with pytest.raises(PolicyError, match="start their corrections at different steps"):
        make_frozen_pilots(cfg, {0: acting, 1: late[1]})


_NO_INFO = {"collect_time": 0.0, "learn_time": 0.0, "action_std": torch.ones(1)}


def _bump(actor: torch.nn.Module) -> None:
    """Stand-in for a PPO update: raise the output layer's bias by 1."""
    with torch.no_grad():
        [m for m in actor.mlp.modules() if isinstance(m, torch.nn.Linear)][-1].bias.add_(1.0)


@pytest.mark.parametrize("mode", ["chain", "simultaneous_shared", "simultaneous_independent"])
def test_a_residual_run_starts_each_policy_once_as_the_apf_flies_on_it_and_records_its_base(mode, tmp_path,
                                                                                             monkeypatch):
    """Updates are replaced by +1 on the output bias: a residual UAV's final policy then outputs exactly the
    number of updates it had (zeroed at its first stage only, not when a refinement continues it)."""
    from formation.chain import ChainTrainer, IndependentLearners

    bases, updates, gates = [], [], []

    def learn(self, n):
        bases.append(self.env.pilots.base)
        gates.append(self.env.pilots.base_from_step)
        updates.append(-1 if self.env.k > 1 else self.env.learners[0])
        _bump(self.alg.actor)

    def iteration(self):
        bases.append(self.venv.pilots.base)
        gates.append(self.venv.pilots.base_from_step)
        updates.append(-2)
        for runner in self.runners:
            _bump(runner.alg.actor)
        return _NO_INFO

    monkeypatch.setattr(StageRunner, "learn", learn)
    monkeypatch.setattr(IndependentLearners, "iteration", iteration)
    cfg = TrainConfig()
    cfg.env.num_uavs, cfg.env.max_steps = 2, 30
    cfg.chain.mode, cfg.chain.rounds, cfg.chain.steps_per_stage, cfg.chain.stage_eval_episodes = mode, 1, 256, 0
    cfg.ppo.num_envs, cfg.ppo.num_steps_per_env = 16, 8
    for residual, observe, std, from_step, escape in (
            ("apf", False, "axis", 0, False), ("apf", True, "axis", 0, False), ("apf", False, "state", 0, False),
            ("apf", False, "axis", 5, False), ("none", False, "axis", 0, False), ("none", False, "axis", 0, True),
            ("apf", True, "axis", 0, True)):
        cfg.ppo.residual, cfg.ppo.observe_base, cfg.ppo.std = residual, observe, std
        cfg.ppo.residual_from_step, cfg.ppo.observe_escape = from_step, escape
        bases.clear(), updates.clear(), gates.clear()
        trainer = ChainTrainer(cfg, tmp_path / f"{residual}{observe}{std}{from_step}{escape}", progress=False)
        trainer.run()
        policies = trainer.policies()
        assert set(policies) == {0, 1} and len(updates) >= 4
        assert all((b is not None) == (residual == "apf") for b in bases)  # the learners fly on the APF
        assert set(gates) == {from_step}  # from the step asked for
        for u, p in policies.items():
            assert p.get("base") == (None if residual == "none" else "apf")
            assert bool(p.get("observe_base")) == observe
            assert p.get("residual_from_step", 0) == from_step
            assert bool(p.get("observe_escape")) == escape
            out = policy_forward(p, torch.randn(32, 33 + 3 * observe + 3 * escape))
            if residual == "apf":
                had = sum(1 for x in updates if x in (u, -1, -2))
                torch.testing.assert_close(out, torch.full_like(out, float(had)), rtol=0, atol=0)
            else:
                assert not torch.allclose(out, out[:1].expand_as(out))  # the initial weights still act


def test_hard_episodes_are_the_apfs_failures_screened_once_and_every_stage_trains_on_them(tmp_path, monkeypatch):
    import formation.chain as chain_mod
    from formation.chain import ChainTrainer
    from formation.evaluate import run_episodes

    seen = []
    monkeypatch.setattr(StageRunner, "learn", lambda self, n: seen.append(self.env.sim.state.trees.clone()))
    cfg = TrainConfig()
    cfg.env.num_uavs, cfg.env.max_steps = 2, 200  # the APF fails about half of these short episodes
    cfg.chain.rounds, cfg.chain.steps_per_stage, cfg.chain.stage_eval_episodes = 0, 256, 0
    cfg.chain.hard_fraction, cfg.chain.hard_screen = 1.0, 12
    cfg.ppo.num_envs, cfg.ppo.num_steps_per_env = 16, 8
    cfg.eval.progress = False
    ChainTrainer(cfg, tmp_path, progress=False).run()
    found = json.loads((tmp_path / "hard_episodes.json").read_text())
    screen = TrainConfig()
    screen.env = cfg.env
    screen.eval.split, screen.eval.seed, screen.eval.episodes, screen.eval.progress = "train", found["seed"], 12, False
    rows = run_episodes(screen, lambda sim: Pilots(sim.num_uavs, APF(screen.apf, screen.env, sim.num_envs,
                                                                      sim.num_uavs, sim.device)))
    failed = [r["episode"] for r in rows if not r["success"]]
    assert found["episodes"] == failed and 0 < len(failed) < 12 and found["screened"] == 12
    pool = ForestSim(cfg.env, RewardConfig(), len(failed), split="train", seed=found["seed"], auto_reset=False)
    pool.reset(episodes=torch.tensor(failed))
    assert len(seen) == 2  # both stages start every env on one of the APF's failures
    for trees in seen:
        assert all(any(torch.equal(t, p) for p in pool.state.trees) for t in trees)
    # a resumed run reads the file, it does not screen again
    monkeypatch.setattr(chain_mod, "run_episodes", lambda *a, **k: pytest.fail("screened twice"))
    keys, fraction = ChainTrainer(cfg, tmp_path, progress=False)._hard_pool()
    assert fraction == 1.0 and len(keys) == len(failed)


@pytest.mark.parametrize("rnn", [0, 8])
def test_a_per_state_std_starts_at_init_std_and_its_policy_file_keeps_the_mean_only(rnn):
    """``ppo.std=state``: the actor outputs a mean and a log std per state. Zeroing a residual start zeroes the
    mean only; the frozen policy is the mean's rows and flies the actor's mean action."""
    from formation.chain import zero_last_layer

    ppo = PPOConfig(std="state", init_std=0.05, obs_normalization=True, rnn_hidden_dim=rnn)
    cfg = train_cfg_dict(ppo)["actor"]
    assert cfg["distribution_cfg"]["class_name"] == "HeteroscedasticGaussianDistribution"
    kind = cfg.pop("class_name")
    model_cls = RNNModel if kind == "RNNModel" else MLPModel
    obs = TensorDict({"policy": torch.randn(64, 33)}, batch_size=[64])
    actor = model_cls(obs, {"actor": ["policy"]}, "actor", 3, **cfg)
    last = [m for m in actor.mlp.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():  # any hidden and mean weights (rsl-rl starts the std rows at 0 and log 0.05), then zero
        for param in actor.mlp.parameters():
            if param is not last.weight and param is not last.bias:
                param.add_(torch.randn_like(param))
        last.weight[:3].normal_(), last.bias[:3].normal_()
    zero_last_layer(actor)
    actor.update_normalization(obs)
    if rnn:
        actor.reset()
    actor(obs, stochastic_output=True)
    torch.testing.assert_close(actor.output_mean, torch.zeros(64, 3))
    torch.testing.assert_close(actor.output_std, torch.full((64, 3), 0.05))
    with torch.no_grad():
        last.weight.add_(torch.randn_like(last.weight))  # a trained actor: mean and std both depend on the state
    if rnn:
        actor.reset()
    actor(obs, stochastic_output=True)
    std = actor.output_std
    assert std.std() > 0
    policy = policy_from_actor(actor, ppo.activation)
    assert policy["weights"][-1].shape == (3, 64) and policy["biases"][-1].shape == (3,)
    if rnn:
        actor.reset()
    expected = actor(obs).detach()
    got = policy_forward(policy, obs["policy"])
    torch.testing.assert_close(got[0] if rnn else got, expected, rtol=1e-5, atol=1e-6)


def test_evaluating_a_residual_run_uses_the_apf_it_was_trained_on(tmp_path):
    from formation.config import Config
    from runners.evaluate import run_env

    trained = TrainConfig()
    trained.apf.escape_steps = trained.apf.escape_steps + 7
    for residual, expected in (("apf", trained.apf.escape_steps), ("none", APFConfig().escape_steps)):
        trained.ppo.residual = residual
        (tmp_path / "config.yaml").write_text(OmegaConf.to_yaml(OmegaConf.structured(trained)))
        assert run_env(tmp_path, Config(), []).apf.escape_steps == expected
    assert run_env(tmp_path, Config(), ["apf.escape_steps=3"]).apf.escape_steps == APFConfig().escape_steps
    trained.ppo.residual = "apf"
    (tmp_path / "config.yaml").write_text(OmegaConf.to_yaml(OmegaConf.structured(trained)))
    assert run_env(tmp_path, Config(), ["apf.escape_steps=3"]).apf.escape_steps == 3


@pytest.mark.parametrize("std_type", ["scalar", "log"])
def test_axis_gaussian_gives_rsl_rls_log_probs_entropy_and_gradients(std_type):
    """The per-axis Gaussian training uses takes the log of each axis' std once; its log-probabilities, entropy
    and their gradients are rsl-rl's ``GaussianDistribution``'s, and so are its samples from the same seed."""
    from rsl_rl.modules.distribution import GaussianDistribution

    from formation.noise import AxisGaussianDistribution

    assert train_cfg_dict(PPOConfig())["actor"]["distribution_cfg"]["class_name"] == \
        "formation.noise:AxisGaussianDistribution"
    ours, theirs = AxisGaussianDistribution(3, 0.3, std_type=std_type), GaussianDistribution(3, 0.3, std_type=std_type)
    with torch.no_grad():
        for d in (ours, theirs):  # a std per axis, unequal
            (d.std_param if std_type == "scalar" else d.log_std_param).mul_(torch.tensor([0.5, 1.0, 2.0]))
    torch.manual_seed(0)
    mean, actions = torch.randn(512, 3), torch.randn(512, 3)
    results = []
    for d in (ours, theirs):
        m = mean.clone().requires_grad_(True)
        d.update(m)
        torch.manual_seed(1)
        sample = d.sample()
        logp, entropy = d.log_prob(actions), d.entropy
        assert logp.shape == entropy.shape == (512,)
        (logp.square().mean() + 3.0 * entropy.mean()).backward()
        std = d.std_param if std_type == "scalar" else d.log_std_param
        results.append((logp.detach(), entropy.detach(), m.grad, std.grad, sample, d.std))
    for a, b in zip(*results, strict=True):
        torch.testing.assert_close(a, b)


def test_correlated_noise_keeps_rsl_rls_gaussian_and_correlates_rollout_samples_only():
    """``ppo.noise_correlation``: rollout samples (under inference mode) follow an AR(1) process of the same
    N(mean, std); the update's samples are independent, and the log-probabilities are the Gaussian's."""
    from formation.noise import CorrelatedGaussianDistribution

    torch.manual_seed(0)
    ppo = PPOConfig(noise_correlation=0.9, init_std=0.5)
    cfg = train_cfg_dict(ppo)["actor"]
    cfg.pop("class_name")
    obs = TensorDict({"policy": torch.randn(4096, 33)}, batch_size=[4096])
    actor = MLPModel(obs, {"actor": ["policy"]}, "actor", 3, **cfg)
    assert isinstance(actor.distribution, CorrelatedGaussianDistribution)

    def noise(mode):
        with mode():
            out = [actor(obs, stochastic_output=True).detach() for _ in range(40)]
            mean = actor(obs).detach()
        return torch.stack([(a - mean) / 0.5 for a in out])

    rollout = noise(torch.inference_mode)
    assert abs(float(rollout.std()) - 1.0) < 0.03  # each step still N(mean, std)
    lag1 = float((rollout[1:] * rollout[:-1]).mean())
    assert abs(lag1 - 0.9) < 0.03
    update = noise(torch.enable_grad)
    assert abs(float((update[1:] * update[:-1]).mean())) < 0.03
    with torch.inference_mode():
        actions = actor(obs, stochastic_output=True)
        mean = actor(obs)  # the deterministic output; the std is init_std until trained
        expected = torch.distributions.Normal(mean, torch.full_like(mean, 0.5)).log_prob(actions).sum(-1)
        torch.testing.assert_close(actor.get_output_log_prob(actions), expected)
    with pytest.raises(ValueError, match="correlation must be in"):
        CorrelatedGaussianDistribution(3, correlation=1.0)


def test_a_stage_trains_with_correlated_noise():
    env = EnvConfig(num_uavs=3, max_steps=20)
    pilots = Pilots(3, APF(APFConfig(), env, 16, 3, torch.device("cpu"))).assign(1, None)
    venv = LearnerVecEnv(env, RewardConfig(), HeuristicConfig(), pilots, 16)
    ppo = PPOConfig(num_envs=16, num_steps_per_env=6, num_mini_batches=3, num_learning_epochs=2,
                    noise_correlation=0.95)
    runner = StageRunner(venv, train_cfg_dict(ppo), None, "cpu")
    before = [p.detach().clone() for p in runner.alg.actor.parameters()]
    runner.learn(2)
    assert any(not torch.equal(b, p) for b, p in zip(before, runner.alg.actor.parameters(), strict=True))
    assert runner.alg.actor.distribution._noise.shape == (16, 3)  # the rollouts' process, one row per env


class _ObsTeacher:
    """A teacher whose answer is the first three numbers of each UAV's observation (the goal direction): a label
    that shows which state it was asked on."""

    name = "obs"

    def __init__(self):
        self.resets = 0

    def act(self, sim: ForestSim) -> torch.Tensor:
        return sim.obs[..., :3].clone()

    def reset(self, env_ids: torch.Tensor) -> None:
        self.resets += len(env_ids)


def _anchored_runner(teacher, num_envs: int = 16, max_steps: int = 20, rnn_hidden_dim: int = 0):
    from formation.imitation import Anchor

    env = EnvConfig(num_uavs=3, max_steps=max_steps)
    ppo = PPOConfig(num_envs=num_envs, num_steps_per_env=6, rnn_hidden_dim=rnn_hidden_dim)
    pilots = Pilots(3, APF(APFConfig(), env, num_envs, 3, torch.device("cpu"))).assign(1, None)
    venv = LearnerVecEnv(env, RewardConfig(), HeuristicConfig(), pilots, num_envs, seed=5, teacher=teacher)
    runner = StageRunner(venv, train_cfg_dict(ppo), None, "cpu")
    return runner, venv, lambda lr, epochs: Anchor(runner.alg.actor, venv, ppo.num_mini_batches, epochs,
                                                   lambda it: lr, seed=0)


@pytest.mark.parametrize("rnn", [0, 8])
def test_the_anchor_takes_the_teachers_labels_on_the_very_states_of_the_rollout(rnn):
    from rsl_rl.utils import unpad_trajectories

    from formation.imitation import Anchor

    teacher = _ObsTeacher()
    runner, venv, make = _anchored_runner(teacher, max_steps=5, rnn_hidden_dim=rnn)
    seen = []

    class Recording(Anchor):
        def step(self, storage):
            labels = torch.stack(self.venv.labels)
            obs = storage.observations["policy"]
            seen.append((obs.clone(), labels.clone()))
            if self.recurrent:  # rsl-rl's recurrent mini-batches, paired with their labels
                batches = storage.recurrent_mini_batch_generator(self.num_mini_batches, 1)
                for batch, (_, target) in zip(batches, self.pairs(storage, labels), strict=True):
                    torch.testing.assert_close(unpad_trajectories(batch.observations, batch.masks)["policy"][..., :3],
                                               target)
            return super().step(storage)

    anchor = make(1e-3, 1)
    runner.anchor = Recording(anchor.actor, venv, anchor.num_mini_batches, 1, anchor.rate, seed=0)
    assert runner.anchor.recurrent == bool(rnn)
    runner.learn(3)  # 18 steps of 5-step episodes: the teacher is reset as they end
    assert len(seen) == 3 and venv.labels == []
    for obs, labels in seen:
        assert labels.shape == (6, 16, 3)
        torch.testing.assert_close(labels, obs[..., :3])  # label t belongs to observation t, row for row
    assert teacher.resets > 0
    assert runner.anchor.last["anchor_lr"] == 1e-3 and runner.anchor.last["anchor_mse"] > 0


@pytest.mark.parametrize("rnn", [0, 8])
def test_the_anchor_pulls_the_mean_toward_the_teacher_and_stops_at_rate_zero(rnn):
    from formation.controllers import Hover

    probe = None
    means = {}
    for lr in (0.0, 3e-3):
        torch.manual_seed(0)
        runner, venv, make = _anchored_runner(Hover(), rnn_hidden_dim=rnn)
        runner.anchor = make(lr, 5)
        if probe is None:
            probe = venv.get_observations()
        actor = runner.alg.actor
        start = [p.clone() for p in actor.parameters()]
        runner.learn(4)
        actor.reset()
        means[lr] = actor(probe).abs().mean().item()
        if lr == 0.0:
            assert "anchor_mse" not in runner.anchor.last and runner.anchor.last["anchor_lr"] == 0.0
            assert venv.labels == []  # labels are taken, and dropped, at every update
        assert not all(torch.equal(a, b) for a, b in zip(start, actor.parameters(), strict=True))
    assert means[3e-3] < means[0.0] / 3, means  # Hover's label is zero: the anchored mean shrinks toward it


def test_the_anchor_rate_falls_linearly_over_the_whole_run_and_a_stage_past_it_has_no_teacher(tmp_path):
    from formation.chain import ChainTrainer

    cfg = TrainConfig(env=EnvConfig(num_uavs=3, max_steps=20), ppo=PPOConfig(num_envs=8, num_steps_per_env=4))
    cfg.chain.order, cfg.chain.rounds, cfg.chain.steps_per_stage = [1, 0], 1, 64  # 4 stages of 2 iterations
    cfg.chain.anchor_lr, cfg.chain.anchor_until = 1e-3, 0.5
    trainer = ChainTrainer(cfg, tmp_path, progress=False)
    assert trainer.iterations == 2 and len(trainer.stages) == 4
    rates = [trainer.anchor_rate(s, it) for s in trainer.stages for it in range(2)]
    assert rates == pytest.approx([1e-3, 0.75e-3, 0.5e-3, 0.25e-3, 0, 0, 0, 0])
    cfg.chain.anchor_lr = 0.0
    assert trainer.anchor_rate(trainer.stages[0], 0) == 0.0


@pytest.mark.parametrize("kind", ["axis", "correlated", "state"])
def test_min_std_floors_the_exploration_std_of_every_distribution(kind):
    """``ppo.min_std``: a std parameter pushed below the floor acts as the floor, in samples, log-probabilities
    and the std rsl-rl reports; without the floor it is what the parameter says."""
    obs = TensorDict({"policy": torch.randn(256, 33)}, batch_size=[256])
    stds = {}
    for floor in (0.0, 0.2):
        ppo = PPOConfig(init_std=0.5, min_std=floor, std="state" if kind == "state" else "axis",
                        noise_correlation=0.9 if kind == "correlated" else 0.0)
        cfg = train_cfg_dict(ppo)["actor"]
        cfg.pop("class_name")
        actor = MLPModel(obs, {"actor": ["policy"]}, "actor", 3, **cfg)
        with torch.no_grad():  # the std collapsed to 0.01 m/s
            if kind == "state":
                [m for m in actor.mlp.modules() if isinstance(m, torch.nn.Linear)][-1].bias[3:].fill_(math.log(0.01))
            else:
                actor.distribution.std_param.fill_(0.01)
            actions = actor(obs, stochastic_output=True)
            mean = actor(obs)
        stds[floor] = actor.output_std
        expected = torch.distributions.Normal(mean, stds[floor]).log_prob(actions).sum(-1)
        torch.testing.assert_close(actor.get_output_log_prob(actions), expected)
        assert abs(float((actions - mean).std()) - float(stds[floor].mean())) < 0.1 * float(stds[floor].mean())
    torch.testing.assert_close(stds[0.0], torch.full((256, 3), 0.01))
    torch.testing.assert_close(stds[0.2], torch.full((256, 3), 0.2))


def test_a_stage_pushed_to_shrink_its_std_stops_at_min_std():
    """A negative entropy coefficient drives the std down in a few updates; with ``ppo.min_std`` the std the
    learner explores with stays at the floor."""
    env = EnvConfig(num_uavs=3, max_steps=20)
    final = {}
    for floor in (0.0, 0.25):
        pilots = Pilots(3, APF(APFConfig(), env, 16, 3, torch.device("cpu"))).assign(1, None)
        venv = LearnerVecEnv(env, RewardConfig(), HeuristicConfig(), pilots, 16)
        ppo = PPOConfig(num_envs=16, num_steps_per_env=6, num_mini_batches=2, num_learning_epochs=4, init_std=0.3,
                        min_std=floor, entropy_coef=-1.0, learning_rate=0.05, schedule="fixed")
        runner = StageRunner(venv, train_cfg_dict(ppo), None, "cpu")
        runner.learn(3)
        runner.alg.actor(venv.get_observations(), stochastic_output=True)
        final[floor] = runner.alg.actor.output_std.detach()
    assert float(final[0.0].max()) < 0.2  # it does shrink without the floor
    torch.testing.assert_close(final[0.25], torch.full_like(final[0.25], 0.25))


def _one_update(ppo: PPOConfig, return_offset: float = 0.0) -> tuple[torch.Tensor, float]:
    """One rollout of 6 steps (no episode ends) and one PPO update of a fresh runner, seeded; the stored rewards and
    how far the update moved the critic's values, mean over the batch (returns raised by ``return_offset``)."""
    torch.manual_seed(0)
    env = EnvConfig(num_uavs=3, max_steps=20)
    pilots = Pilots(3, APF(APFConfig(), env, 16, 3, torch.device("cpu"))).assign(1, None)
    venv = LearnerVecEnv(env, RewardConfig(), HeuristicConfig(), pilots, 16)
    runner = StageRunner(venv, train_cfg_dict(ppo), None, "cpu")
    with torch.inference_mode():
        obs = venv.get_observations()
        for _ in range(ppo.num_steps_per_env):
            obs, rewards, dones, extras = venv.step(runner.alg.act(obs))
            runner.alg.process_env_step(obs, rewards, dones, extras)
        runner.alg.compute_returns(obs)
    storage = runner.alg.storage
    stored = storage.rewards.clone()
    storage.returns = storage.values + return_offset
    flat = storage.observations.flatten(0, 1)
    with torch.no_grad():
        before = runner.alg.critic(flat)
    runner.alg.update()
    with torch.no_grad():
        moved = float((runner.alg.critic(flat) - before).mean())
    return stored, moved


def test_the_reward_scale_multiplies_what_ppo_stores():
    ppo = PPOConfig(num_envs=16, num_steps_per_env=6)
    plain, _ = _one_update(ppo)
    ppo.reward_scale = 0.05
    scaled, _ = _one_update(ppo)
    assert plain.abs().max() > 0
    torch.testing.assert_close(scaled, 0.05 * plain)


def test_the_clipped_value_loss_holds_the_critic_back_and_the_option_lifts_it():
    ppo = PPOConfig(num_envs=16, num_steps_per_env=6, schedule="fixed", learning_rate=1e-3)
    _, clipped = _one_update(ppo, return_offset=50.0)
    ppo.clip_value_loss = False
    _, free = _one_update(ppo, return_offset=50.0)
    # 20 Adam steps toward returns 50 above the values: rsl-rl's clip stops each sample's gradient once it is
    # clip_param (0.2) from its collected value (momentum carries it a little further); without it, twice as far
    assert 0 < clipped < 1.0 and free > 1.5 * clipped


@pytest.mark.parametrize("carry", [False, True])
def test_continued_episodes_carry_the_simulator_and_its_episodes_into_the_next_stage(tmp_path, monkeypatch, carry):
    """``chain.continue_episodes``: a stage's envs start where the previous stage's stopped (the same simulator,
    its step counters part-way through episodes); without it every stage starts a new simulator at step 0."""
    import formation.chain as chain_module

    seen = []

    class Watched(LearnerVecEnv):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            seen.append((self.sim, self.sim.state.step.clone()))

    monkeypatch.setattr(chain_module, "LearnerVecEnv", Watched)
    cfg = TrainConfig()
    cfg.env.num_uavs, cfg.env.max_steps = 2, 60
    cfg.chain.mode, cfg.chain.rounds, cfg.chain.steps_per_stage, cfg.chain.stage_eval_episodes = \
        "simultaneous_shared", 0, 512, 0
    cfg.chain.continue_episodes = carry
    cfg.ppo.num_envs, cfg.ppo.num_steps_per_env = 16, 8
    trainer = chain_module.ChainTrainer(cfg, tmp_path / "run", progress=False)
    trainer.run()
    assert len(seen) == len(trainer.stages) == 2
    (first, start1), (second, start2) = seen
    assert (start1 == 0).all()
    if carry:
        assert second is first and (start2 > 0).any() and (start2 < cfg.env.max_steps).all()
    else:
        assert second is not first and (start2 == 0).all()


def _init_cfg(mode: str, memory: int, steps: int = 256) -> TrainConfig:
    cfg = TrainConfig()
    cfg.env.num_uavs, cfg.env.max_steps = 2, 30
    cfg.chain.mode, cfg.chain.rounds, cfg.chain.steps_per_stage, cfg.chain.stage_eval_episodes = mode, 0, steps, 0
    cfg.ppo.num_envs, cfg.ppo.num_steps_per_env, cfg.ppo.rnn_hidden_dim = 16, 8, memory
    cfg.ppo.obs_normalization = True
    return cfg


@pytest.mark.parametrize(("mode", "memory"), [("chain", 0), ("simultaneous_shared", 8)])
def test_init_run_starts_each_actor_from_a_finished_runs_policy(tmp_path, mode, memory):
    """``chain.init_run``: a first stage whose PPO trains only the critic (``critic_warmup`` over every iteration)
    ends with the policies of the run it started from, each UAV its own in a chain, GRU and normaliser included; a
    run that trains the actor moves away from them."""
    from formation.chain import ChainTrainer

    source = _init_cfg(mode, memory, steps=0)
    source.chain.imitation_steps, source.chain.imitation_epochs = 160, 2
    ChainTrainer(source, tmp_path / "source", progress=False).run()
    started = {}
    for warmup in (1000, 0):
        cfg = _init_cfg(mode, memory)
        cfg.chain.init_run, cfg.chain.critic_warmup, cfg.ppo.freeze_normalizer = str(tmp_path / "source"), warmup, True
        trainer = ChainTrainer(cfg, tmp_path / f"warmup{warmup}", progress=False)
        if mode == "simultaneous_shared":
            trainer.stages = trainer.stages[:1]  # the stage that starts from the file (the next continues from it)
        trainer.run()
        started[warmup] = trainer.policies()
    before = ChainTrainer(source, tmp_path / "source", progress=False).policies()
    assert set(before) == set(started[1000]) == {0, 1}
    obs = torch.randn(64, 33) * 2
    for u in (0, 1):
        for key in ("weights", "biases"):
            for a, b in zip(before[u][key], started[1000][u][key], strict=True):
                torch.testing.assert_close(a, b, rtol=0, atol=0)
        torch.testing.assert_close(before[u]["obs_mean"], started[1000][u]["obs_mean"], rtol=0, atol=0)
        torch.testing.assert_close(before[u]["obs_std"], started[1000][u]["obs_std"], rtol=0, atol=0)
        assert ("gru" in started[1000][u]) == bool(memory)
        assert not torch.allclose(_mean_action(before[u], obs), _mean_action(started[0][u], obs))
    if mode == "chain":  # each UAV from its own file
        assert not torch.allclose(_mean_action(before[0], obs), _mean_action(before[1], obs))


def _mean_action(policy: dict, obs: torch.Tensor) -> torch.Tensor:
    out = policy_forward(policy, obs)
    return out[0] if isinstance(out, tuple) else out  # a GRU policy also returns its hidden state


def test_init_run_refuses_what_does_not_fit(tmp_path):
    from formation.chain import ChainTrainer, RunError
    from formation.config import ConfigError, validate
    from formation.policies import PolicyError

    source = _init_cfg("simultaneous_shared", 0, steps=0)
    source.chain.imitation_steps, source.chain.imitation_epochs = 160, 1
    ChainTrainer(source, tmp_path / "source", progress=False).run()
    cfg = _init_cfg("simultaneous_shared", 0)
    cfg.chain.init_run = str(tmp_path / "source")
    with pytest.raises(ConfigError, match="set ppo.freeze_normalizer=true"):
        validate(cfg)
    cfg.ppo.freeze_normalizer = True
    cfg.chain.imitation_steps = 160
    with pytest.raises(ConfigError, match="chain.init_run: starts the actors from a finished run's policies"):
        validate(cfg)
    cfg.chain.imitation_steps, cfg.ppo.std = 0, "state"
    with pytest.raises(ConfigError, match="ppo.std=state starts from scratch"):
        validate(cfg)
    cfg.ppo.std = "axis"
    validate(cfg)
    cfg.ppo.hidden_dims = [32, 32]
    with pytest.raises(PolicyError, match=r"has layers \[\(64, 33\), \(64, 64\), \(3, 64\)\], this run's actor"):
        ChainTrainer(cfg, tmp_path / "run", progress=False).run()
    cfg.ppo.hidden_dims, cfg.ppo.rnn_hidden_dim = [64, 64], 8
    with pytest.raises(PolicyError, match="has no GRU memory"):
        ChainTrainer(cfg, tmp_path / "run", progress=False).run()
    cfg.ppo.rnn_hidden_dim, cfg.ppo.observe_escape = 0, True
    with pytest.raises(PolicyError, match="records observe_escape=None, this run True"):
        ChainTrainer(cfg, tmp_path / "run", progress=False).run()
    cfg.ppo.observe_escape, cfg.chain.init_run = False, str(tmp_path / "nothing")
    with pytest.raises(RunError, match="is not a run dir with policies/"):
        ChainTrainer(cfg, tmp_path / "run", progress=False).run()
    assert not (tmp_path / "run").exists()  # refused before any work


def _tiny_run(run_dir: Path, mode: str, seed: int = 0, **env) -> Path:
    """A finished tiny training run of 2 UAVs in ``run_dir``, with the config.yaml runners/run.py writes."""
    from formation.chain import ChainTrainer

    cfg = TrainConfig(seed=seed)
    cfg.env.num_uavs, cfg.env.max_steps = 2, 30
    for key, value in env.items():
        setattr(cfg.env, key, value)
    cfg.chain.mode, cfg.chain.rounds, cfg.chain.steps_per_stage, cfg.chain.stage_eval_episodes = mode, 0, 128, 0
    cfg.ppo.num_envs, cfg.ppo.num_steps_per_env = 16, 8
    ChainTrainer(cfg, run_dir, progress=False).run()
    (run_dir / "config.yaml").write_text(OmegaConf.to_yaml(OmegaConf.structured(cfg)))
    return run_dir


@pytest.mark.parametrize("mode", ["simultaneous_shared", "chain"])
def test_a_shared_policy_flies_a_formation_of_any_size_and_per_uav_policies_refuse_one(mode, tmp_path):
    """A shared policy's observation (SPEC 3) does not depend on the number of UAVs, so ``runners/evaluate.py``
    flies its run's one policy in every UAV of a formation of another ``env.num_uavs``; a run of one policy per UAV
    stops with one line naming env.num_uavs and exit 2."""
    from formation.chain import make_frozen_pilots
    from formation.config import Config, ConfigError
    from formation.evaluate import run_episodes
    from runners.evaluate import run_env, run_policies

    run_dir = _tiny_run(tmp_path / mode, mode)
    assert set(run_policies(run_dir, run_env(run_dir, Config(), []))) == {0, 1}
    four = run_env(run_dir, Config(), ["env.num_uavs=4"])
    four.eval.episodes, four.eval.batch_size, four.eval.progress = 3, 3, False
    if mode == "chain":
        with pytest.raises(ConfigError, match="one policy per UAV of 2") as err:
            run_policies(run_dir, four)
        assert err.value.key == "env.num_uavs"
        ev = subprocess.run([sys.executable, str(ROOT / "runners" / "evaluate.py"), "controller=ppo", f"run={run_dir}",
                             "env.num_uavs=4", "eval.episodes=3", f"hydra.run.dir={tmp_path / 'ev'}"],
                            capture_output=True, text=True, timeout=300, cwd=tmp_path)
        assert ev.returncode == 2 and ev.stderr.strip().startswith("error: env.num_uavs:"), ev.stderr[-2000:]
        assert len(ev.stderr.strip().splitlines()) == 1
        return
    policies = run_policies(run_dir, four)
    saved = torch.load(run_dir / "policies" / "uav0.pt", weights_only=True)
    assert set(policies) == {0, 1, 2, 3}
    assert all(torch.equal(w, s) for p in policies.values() for w, s in zip(p["weights"], saved["weights"],
                                                                              strict=True))
    rows = run_episodes(four, make_frozen_pilots(four, policies))
    assert len(rows) == 3 and all(r["steps"] >= 1 for r in rows)


def test_an_ensemble_of_runs_is_checked_and_flies_the_mean_of_their_policies(tmp_path):
    """``runners/evaluate.py controller=ppo run=A ensemble=[B, ...]``: a run beside itself flies as it does alone,
    another seed's run changes the flight, and a run of another task, another architecture or another controller is
    one line and exit 2."""
    from formation.config import Config, ConfigError
    from runners.evaluate import evaluate, run_env

    a, b = _tiny_run(tmp_path / "a", "chain"), _tiny_run(tmp_path / "b", "chain", seed=1)
    other = _tiny_run(tmp_path / "other", "chain", num_trees=20)
    cfg = run_env(a, Config(), [])
    cfg.eval.episodes, cfg.eval.batch_size, cfg.eval.progress, cfg.env.max_steps = 6, 6, False, 30
    alone = evaluate(cfg, "ppo", a)[0]
    assert evaluate(cfg, "ppo", a, ensemble=[str(a)])[0] == alone  # (x + x) / 2 is x to the bit
    paths = [[r["path_cost"] for r in rows] for rows in (alone, evaluate(cfg, "ppo", a, ensemble=[str(b)])[0])]
    assert paths[0] != paths[1]
    with pytest.raises(ConfigError, match="another task") as err:
        evaluate(cfg, "ppo", a, ensemble=[str(other)])
    assert err.value.key == "ensemble"
    for args, message in ((["controller=apf", f"ensemble=[{b}]"], "is for controller=ppo"),
                          (["controller=ppo", f"run={a}", f"ensemble=[{other}]"], "trained on another task")):
        ev = subprocess.run([sys.executable, str(ROOT / "runners" / "evaluate.py"), *args, "eval.episodes=3",
                             f"hydra.run.dir={tmp_path / 'ev'}"], capture_output=True, text=True, timeout=300)
        assert ev.returncode == 2 and len(ev.stderr.strip().splitlines()) == 1 and message in ev.stderr, ev.stderr
