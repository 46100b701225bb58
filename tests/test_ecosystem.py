"""The project in the ecosystem: PettingZoo and Gymnasium APIs, exported policies under onnxruntime,
TensorBoard logs, and ``python -m formation --help``."""

from __future__ import annotations

import re
import subprocess
import sys
import warnings
from dataclasses import asdict
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

import formation  # noqa: F401 - registers formation/Forest-v0
from formation.apf import APF
from formation.chain import ChainTrainer, make_frozen_pilots
from formation.config import ChainConfig, EnvConfig, EvalConfig, PPOConfig, RewardConfig, SimConfig, TrainConfig
from formation.evaluate import run_episodes
from formation.policies import load_policy, policy_forward

ROOT = Path(__file__).resolve().parent.parent
pettingzoo = pytest.importorskip("pettingzoo")
ort = pytest.importorskip("onnxruntime")


# ---------------------------------------------------------------- PettingZoo and Gymnasium
def test_parallel_env_passes_pettingzoo_parallel_api_test():
    from pettingzoo.test import parallel_api_test

    from formation.pettingzoo import parallel_env

    env = parallel_env(reward="ours")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        parallel_api_test(env, num_cycles=1000)
    assert not [str(w.message) for w in caught if "agent" in str(w.message).lower()]
    assert env.possible_agents == [f"uav_{i}" for i in range(9)]
    assert env.observation_space("uav_0").shape == (33,) and env.action_space("uav_8").shape == (3,)
    assert env.state().shape == env.state_space.shape == (9 * 33,)


def test_aec_env_passes_pettingzoo_api_test():
    from pettingzoo.test import api_test

    from formation.pettingzoo import env

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # PettingZoo warns about unbounded observation spaces
        api_test(env(env={"num_uavs": 4, "pattern": "line"}), num_cycles=50)


def test_parallel_env_flies_the_evaluation_episodes_of_the_batched_simulator():
    """APF actions for every agent reproduce runners/evaluate.py's APF episodes, step count and outcome."""
    from formation.pettingzoo import parallel_env

    cfg = TrainConfig(env=EnvConfig(num_uavs=4, pattern="line", max_steps=120),
                      eval=EvalConfig(episodes=3, batch_size=3, seed=5, progress=False))
    reference = run_episodes(cfg, make_frozen_pilots(cfg, {}))
    zoo = parallel_env(env=asdict(cfg.env), split="eval")
    apf = APF(cfg.apf, cfg.env, 1, cfg.env.num_uavs, zoo.sim.device)
    for row in reference:
        obs, _ = zoo.reset(seed=5, options={"episode": row["episode"]})
        apf.reset(torch.tensor([0]))
        steps = 0
        while zoo.agents:
            act = apf.act(zoo.sim)[0].numpy()
            obs, rewards, term, trunc, infos = zoo.step({a: act[i] for i, a in enumerate(zoo.agents)})
            steps += 1
        assert steps == row["steps"]
        assert infos["uav_0"]["success"] == row["success"]
        assert trunc["uav_0"] == row["timeout"]
        assert set(rewards) == set(zoo.possible_agents)


def test_each_agent_gets_its_own_reward_terms():
    from formation.pettingzoo import parallel_env

    zoo = parallel_env(reward="paper")
    zoo.reset(seed=1)
    rng = np.random.default_rng(0)
    obs, rewards, _, _, infos = zoo.step({a: rng.uniform(-0.4, 0.4, 3).astype(np.float32) for a in zoo.agents})
    for a in zoo.possible_agents:
        assert rewards[a] == pytest.approx(sum(infos[a]["terms"].values()), abs=1e-5)
    assert len({round(r, 6) for r in rewards.values()}) > 1  # different actions, different path costs


def test_reward_presets_of_the_zoo_env_match_conf():
    from formation.pettingzoo import reward_preset

    for name in ("paper", "ours"):
        raw = OmegaConf.to_container(OmegaConf.load(ROOT / "conf" / "reward" / f"{name}.yaml"))
        raw.pop("defaults", None)
        assert asdict(reward_preset(name)) == asdict(RewardConfig(**raw))


def test_gymnasium_id_still_passes_check_env():
    from gymnasium.utils.env_checker import check_env

    env = gymnasium.make("formation/Forest-v0")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env.unwrapped)


@pytest.mark.parametrize("mode", ["next_step", "same_step"])
def test_make_vec_steps_the_envs_as_one_batch_with_the_single_envs_episodes(mode):
    """``gymnasium.make_vec`` gives the batched vector env; each of its envs flies the episodes that
    ``ForestEnv.reset(seed, options={"episode": k})`` flies with the same actions, with Gymnasium's next-step
    autoreset between them (a restart step: action ignored, reward 0, no flag) or its same-step autoreset (the next
    episode's first observation at once, the last one in ``infos["final_obs"]``). The rewards include the
    heuristic and our shaping: the progress term, whose end position the vector env rebuilds where an env restarted
    (``learner_env.learner_shaping``) and the single env reads from its state."""
    from formation.gym_env import ForestVectorEnv

    options = {"env": {"num_uavs": 4, "pattern": "line", "max_steps": 30},
               "reward": {"collision_ends_episode": True, "collision_penalty": -100.0, "progress_weight": 25.0,
                          "arrival_bonus": 50.0},
               "heuristic": {"lam": 0.2}}
    num_envs, steps, seed = 4, 75, 3
    venv = gymnasium.make_vec("formation/Forest-v0", num_envs=num_envs, autoreset_mode=mode, **options)
    assert isinstance(venv.unwrapped, ForestVectorEnv)
    assert venv.metadata["autoreset_mode"] == gymnasium.vector.AutoresetMode(
        {"next_step": "NextStep", "same_step": "SameStep"}[mode])
    assert venv.observation_space.shape == (num_envs, 33) and venv.action_space.shape == (num_envs, 3)
    obs, infos = venv.reset(seed=seed)
    np.testing.assert_array_equal(infos["episode_index"], np.arange(num_envs))
    actions = np.random.default_rng(0).uniform(-0.4, 0.4, (steps, num_envs, 3)).astype(np.float32)
    flown = [(obs, None, None, None, infos)]
    for t in range(steps):
        flown.append(venv.step(actions[t]))
    single = gymnasium.make("formation/Forest-v0", **options).unwrapped
    episodes_seen = set()
    for i in range(num_envs):
        t, episode, ends = 0, i, 0
        first, _ = single.reset(seed=seed, options={"episode": episode})
        np.testing.assert_allclose(flown[0][0][i], first, atol=1e-5, rtol=0)
        while t < steps:
            episodes_seen.add(episode)
            o, r, te, tr, _ = single.step(actions[t, i])
            t += 1
            vo, vr, vte, vtr, vinfo = flown[t]
            assert vinfo["episode_index"][i] == episode
            assert vr[i] == pytest.approx(r, abs=1e-4) and (vte[i], vtr[i]) == (te, tr)
            if not (te or tr):
                np.testing.assert_allclose(vo[i], o, atol=1e-5, rtol=0)
                continue
            ends += 1
            if t == steps:
                break
            if mode == "next_step":  # the episode's last observation now, a restart step next
                np.testing.assert_allclose(vo[i], o, atol=1e-5, rtol=0)
                t += 1
                vo, vr, vte, vtr, vinfo = flown[t]
                assert vr[i] == 0.0 and not vte[i] and not vtr[i]
                episode = int(vinfo["episode_index"][i])
            else:  # the next episode's first observation now, the last one in final_obs
                assert vinfo["_final_obs"][i] and vinfo["final_info"]["episode_index"][i] == episode
                np.testing.assert_allclose(vinfo["final_obs"][i], o, atol=1e-5, rtol=0)
                episode = int(flown[t + 1][4]["episode_index"][i])
            first, _ = single.reset(seed=seed, options={"episode": episode})
            np.testing.assert_allclose(vo[i], first, atol=1e-5, rtol=0)
        assert ends >= 2  # 30-step episodes in 75 steps
    assert len(episodes_seen) > num_envs and episodes_seen == set(range(len(episodes_seen)))


def test_vector_env_refuses_what_it_cannot_do():
    from formation.gym_env import ForestVectorEnv
    from formation.sim import ForestSim

    with pytest.raises(ValueError, match="autoreset_mode must be 'next_step' or 'same_step'"):
        ForestVectorEnv(2, autoreset_mode="disabled")
    with pytest.raises(ValueError, match="num_envs must be at least 1"):
        ForestVectorEnv(0)
    with pytest.raises(ValueError, match="learner 9 does not exist"):
        ForestVectorEnv(2, learner=9)
    with pytest.raises(ValueError, match="final_obs is for same-step resets"):
        ForestSim(EnvConfig(num_uavs=3), RewardConfig(), 2, auto_reset="next_step", final_obs=True)
    with pytest.raises(ValueError, match="auto_reset must be True, False or 'next_step'"):
        ForestSim(EnvConfig(num_uavs=3), RewardConfig(), 2, auto_reset="same")


def test_sb3_trains_on_the_batched_envs_with_terminal_observations():
    """``formation.sb3.ForestSB3VecEnv``: SB3's VecEnv over the batched envs; an ended episode's last observation
    is the single env's, time-outs are marked for bootstrapping, and SB3's PPO trains on it."""
    sb3 = pytest.importorskip("stable_baselines3")
    from formation.sb3 import ForestSB3VecEnv

    options = {"env": {"num_uavs": 4, "pattern": "line", "max_steps": 12}, "reward": {"collision_ends_episode": True}}
    env = ForestSB3VecEnv(4, seed=2, **options)
    obs = env.reset()
    assert obs.shape == (4, 33)
    actions = np.random.default_rng(1).uniform(-0.4, 0.4, (12, 4, 3)).astype(np.float32)
    for t in range(12):
        obs, rewards, dones, infos = env.step(actions[t])
    single = gymnasium.make("formation/Forest-v0", **options).unwrapped
    for e in range(4):
        if not dones[e]:
            continue  # (a crash ended this env's episode before the time limit)
        single.reset(seed=2, options={"episode": e})
        for t in range(12):
            last, _, terminated, truncated, _ = single.step(actions[t, e])
        np.testing.assert_allclose(infos[e]["terminal_observation"], last, atol=1e-5, rtol=0)
        assert infos[e]["TimeLimit.truncated"] == (truncated and not terminated)
        first, _ = single.reset(seed=2, options={"episode": int(env.env.sim.state.episode[e])})
        np.testing.assert_allclose(obs[e], first, atol=1e-5, rtol=0)
    assert dones.any()
    model = sb3.PPO("MlpPolicy", env, n_steps=8, batch_size=16, n_epochs=1, seed=0, device="cpu")
    model.learn(64)
    assert model.num_timesteps == 64


# ---------------------------------------------------------------- exported policies
def _tiny_run(run_dir: Path, rnn_hidden_dim: int = 0) -> Path:
    cfg = TrainConfig(env=EnvConfig(num_uavs=3, max_steps=60),
                      chain=ChainConfig(rounds=0, steps_per_stage=256, stage_eval_episodes=0),
                      ppo=PPOConfig(num_envs=16, num_steps_per_env=8, obs_normalization=True, init_std=0.3,
                                    rnn_hidden_dim=rnn_hidden_dim),
                      sim=SimConfig(compile="off"), eval=EvalConfig(episodes=3, batch_size=3, progress=False))
    (run_dir / "config.yaml").write_text(OmegaConf.to_yaml(OmegaConf.structured(cfg)))
    torch.set_num_threads(1)
    ChainTrainer(cfg, run_dir, progress=False).run()
    return run_dir


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    """A tiny finished chain (3 UAVs, one stage each, observation normalisation on) with its exports."""
    return _tiny_run(tmp_path_factory.mktemp("run"))


def test_onnx_exports_give_the_torch_policy_actions(tiny_run):
    gen = torch.Generator().manual_seed(0)
    obs = torch.randn(512, 33, generator=gen) * 2.0
    for u in range(3):
        session = ort.InferenceSession(str(tiny_run / "export" / f"uav{u}.onnx"))
        assert [i.name for i in session.get_inputs()] == ["obs"]
        assert [o.name for o in session.get_outputs()] == ["actions"]
        onnx_actions = np.concatenate([session.run(["actions"], {"obs": obs[i:i + 1].numpy()})[0]
                                       for i in range(0, 64)])  # the export's batch size is fixed at 1
        policy = load_policy(tiny_run / "policies" / f"uav{u}.pt", obs_dim=33)
        assert float(policy["obs_std"].sub(1).abs().max()) > 1e-3  # the normaliser is really in play
        torch_actions = policy_forward(policy, obs[:64])
        np.testing.assert_allclose(onnx_actions, torch_actions.numpy(), atol=1e-5, rtol=0)
        jit = torch.jit.load(str(tiny_run / "export" / f"uav{u}.pt"))
        with torch.no_grad():
            np.testing.assert_allclose(jit(obs).numpy(), policy_forward(policy, obs).numpy(), atol=1e-5, rtol=0)


def assert_fly_onnx_agrees_with_the_evaluation(run_dir: Path) -> dict[int, dict]:
    """``examples/fly_onnx.py`` on 3 episodes of seed 0 gives the outcomes of the project's evaluation of the
    run's policy files on the same episodes; returns those policies."""
    sys.path.insert(0, str(ROOT / "examples"))
    try:
        from fly_onnx import fly
    finally:
        sys.path.remove(str(ROOT / "examples"))
    rows = fly(run_dir, episodes=3, seed=0)
    cfg = TrainConfig(env=EnvConfig(num_uavs=3, max_steps=60),
                      eval=EvalConfig(episodes=3, batch_size=3, seed=0, progress=False))
    policies = {u: load_policy(run_dir / "policies" / f"uav{u}.pt") for u in range(3)}
    reference = run_episodes(cfg, make_frozen_pilots(cfg, policies))
    assert [(r["success"], r["steps"]) for r in rows] == [(r["success"], r["steps"]) for r in reference]
    return policies


def test_fly_onnx_example_agrees_with_the_project_evaluation(tiny_run):
    assert_fly_onnx_agrees_with_the_evaluation(tiny_run)
    out = subprocess.run([sys.executable, str(ROOT / "examples" / "fly_onnx.py"), str(tiny_run), "--episodes", "1"],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert re.search(r"^success: \d/1$", out.stdout, re.M)


def test_fly_onnx_example_refuses_a_dir_that_is_not_a_training_run(tmp_path):
    (tmp_path / "config.yaml").write_text("env: {}\n")  # a config, but no export/
    for run_dir, missing in ((tmp_path / "nope", "no config.yaml and no export"), (tmp_path, "no export")):
        out = subprocess.run([sys.executable, str(ROOT / "examples" / "fly_onnx.py"), str(run_dir)],
                             capture_output=True, text=True, timeout=120, cwd=ROOT)
        assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
        assert f"error: {run_dir} is not a finished training run: it has {missing} " in out.stderr


def test_fly_onnx_example_carries_a_recurrent_policys_memory(tmp_path):
    """GRU policies (``ppo.rnn_hidden_dim``): their ONNX exports take and return the hidden state; the example
    flies them episode for episode as the project's evaluation does."""
    run_dir = _tiny_run(tmp_path, rnn_hidden_dim=8)
    session = ort.InferenceSession(str(run_dir / "export" / "uav0.onnx"))
    assert [i.name for i in session.get_inputs()] == ["obs", "h_in"]
    policy = load_policy(run_dir / "policies" / "uav0.pt")
    obs = torch.randn(6, 1, 33, generator=torch.Generator().manual_seed(0)) * 2.0
    h_onnx, h_torch = np.zeros((1, 1, 8), np.float32), None
    for t in range(6):
        onnx_action, h_onnx = session.run(["actions", "h_out"], {"obs": obs[t].numpy(), "h_in": h_onnx})
        torch_action, h_torch = policy_forward(policy, obs[t], h_torch)
        np.testing.assert_allclose(onnx_action, torch_action.detach().numpy(), atol=1e-5, rtol=0)
    forgetful = session.run(["actions"], {"obs": obs[5].numpy(), "h_in": np.zeros((1, 1, 8), np.float32)})[0]
    assert np.abs(forgetful - onnx_action).max() > 1e-4  # the memory changes the action
    policies = assert_fly_onnx_agrees_with_the_evaluation(run_dir)
    assert all("gru" in p for p in policies.values())


def test_readme_onnx_example_runs(tiny_run):
    """The ```python block of the README that uses onnxruntime, run against the tiny run."""
    readme = (ROOT / "README.md").read_text()
    blocks = [b for b in re.findall(r"```python\n(.*?)```", readme, re.S) if "InferenceSession" in b]
    if not blocks:
        pytest.skip("README has no ONNX example yet")
    code, count = re.subn(r'^run = .*$', f"run = {str(tiny_run)!r}", blocks[0], count=1, flags=re.M)
    assert count == 1, "the README example names its run dir on a line `run = ...`"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert "success:" in out.stdout


@pytest.mark.parametrize("marker", ["gymnasium.make_vec", "ForestSB3VecEnv"])
def test_readme_vector_env_examples_run(marker):
    """The README's ```python blocks for the batched vector env and SB3, run at tiny sizes (each size named in
    the block is replaced, and must be there to be replaced)."""
    pytest.importorskip("stable_baselines3")
    readme = (ROOT / "README.md").read_text()
    blocks = [b for b in re.findall(r"```python\n(.*?)```", readme, re.S) if marker in b and "import" in b]
    assert len(blocks) == 1, f"one README example uses {marker}"
    code = blocks[0]
    tiny = {"1024": "4", 'compile="auto"': 'compile="off"'}
    if marker == "ForestSB3VecEnv":
        tiny |= {"n_steps=24, batch_size=6144": "n_steps=8, batch_size=16", "learn(1_000_000)": "learn(32)"}
    for old, new in tiny.items():
        assert old in code, f"the README example no longer has {old}"
        code = code.replace(old, new)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr


def test_tensorboard_reads_the_stage_logs(tiny_run):
    from tensorboard.backend.event_processing.event_multiplexer import EventMultiplexer

    mux = EventMultiplexer().AddRunsFromDirectory(str(tiny_run / "stages"))  # what `tensorboard --logdir` does
    mux.Reload()
    runs = mux.Runs()
    assert len(runs) == 3
    tags = next(iter(runs.values()))["scalars"]
    assert any("loss" in t.lower() for t in tags), tags


# ---------------------------------------------------------------- command line
def test_python_m_formation_help_lists_groups_and_presets():
    out = subprocess.run([sys.executable, "-m", "formation", "--help"], capture_output=True, text=True, timeout=60,
                         cwd=ROOT)
    assert out.returncode == 0, out.stderr
    for group in ("env", "reward", "ppo", "chain", "heuristic", "apf", "eval", "sim", "experiment"):
        assert re.search(rf"^\s*{group}\b", out.stdout, re.M), group
    for preset in ("paper", "ours", "ours_warm", "quick", "simultaneous_shared"):
        assert f"experiment={preset}" in out.stdout
    assert "runners/run.py" in out.stdout and "runners/evaluate.py" in out.stdout
