"""Others' tools on pfdrl, with no adapter code: MARL libraries on `parallel_env()` (the [interop]
extra: SuperSuit, skrl, TorchRL) and a peer reading a log with the stock mcap reader into pandas."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pettingzoo")

from pfdrl_cli.sim.pettingzoo import parallel_env  # noqa: E402


def test_supersuit_vector_env_of_unseeded_copies_differs_and_seeded_is_exact():
    """SuperSuit's route to Stable-Baselines3: every copy is a pickled clone of one env."""
    ss = pytest.importorskip("supersuit")
    venv = ss.concat_vec_envs_v1(ss.pettingzoo_env_to_vec_env_v1(parallel_env("smoke")), 3, num_cpus=0,
                                 base_class="gymnasium")
    obs, _ = venv.reset()
    N = 2  # smoke's UAVs: each copy contributes N rows
    assert obs.shape == (3 * N, 16) and obs.dtype == np.float32
    starts = [obs[i * N] for i in range(3)]
    assert not np.array_equal(starts[0], starts[1]) and not np.array_equal(starts[1], starts[2])
    obs, rew, term, trunc, infos = venv.step(np.zeros((3 * N, 2), np.float32))
    assert rew.shape == (3 * N,) and not term.any() and not trunc.any()
    assert infos[0].keys() == {"rate_bps", "violations", "slot"} and infos[0]["slot"] == 1
    a, _ = venv.reset(seed=5)
    b, _ = venv.reset(seed=5)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a[0], a[N])  # copy i gets seed 5 + i


def test_skrl_pettingzoo_wrapper_trains_ippo(tmp_path):
    torch = pytest.importorskip("torch")
    pytest.importorskip("skrl")
    from skrl.envs.wrappers.torch import wrap_env
    from skrl.memories.torch import RandomMemory
    from skrl.multi_agents.torch.ippo import IPPO, IPPO_CFG
    from skrl.trainers.torch import SequentialTrainer
    from skrl.utils.model_instantiators.torch import deterministic_model, gaussian_model

    env = wrap_env(parallel_env("smoke", seed=0), wrapper="pettingzoo")
    obs, infos = env.reset()
    agents = env.possible_agents
    assert agents == ["uav_0", "uav_1"] and infos["uav_0"] == {"rate_bps": 0.0, "violations": 0, "slot": 0}
    assert all(o.dtype == torch.float32 and o.shape == (1, 16) for o in obs.values())
    assert all(s.dtype == torch.float32 and s.shape == (1, 16) for s in env.state().values())

    net = [{"name": "net", "input": "OBSERVATIONS", "layers": [32], "activations": "elu"}]
    models = {a: {"policy": gaussian_model(observation_space=env.observation_space(a), action_space=env.action_space(a),
                                            device=env.device, clip_actions=True, network=net, output="ACTIONS"),
                  "value": deterministic_model(observation_space=env.observation_space(a),
                                               action_space=env.action_space(a), device=env.device, network=net,
                                               output="ONE")}
              for a in agents}
    policy = models["uav_0"]["policy"]
    policy.init_state_dict(role="policy")  # the instantiated networks are lazy
    before = [p.detach().clone() for p in policy.parameters()]
    # skrl 2.1.1 expands a config's {}-valued *_kwargs as "per agent" and then finds no agent in them
    kwargs = ("learning_rate_scheduler_kwargs", "observation_preprocessor_kwargs", "state_preprocessor_kwargs",
              "value_preprocessor_kwargs")
    per_agent = {k: {a: {} for a in agents} for k in kwargs}
    cfg = IPPO_CFG(rollouts=10, learning_epochs=1, mini_batches=1, **per_agent)
    cfg.experiment.directory, cfg.experiment.write_interval, cfg.experiment.checkpoint_interval = str(tmp_path), 0, 0
    agent = IPPO(possible_agents=agents, models=models,
                 memories={a: RandomMemory(memory_size=10, num_envs=env.num_envs, device=env.device) for a in agents},
                 observation_spaces=env.observation_spaces, state_spaces=env.state_spaces,
                 action_spaces=env.action_spaces, device=env.device, cfg=cfg)
    SequentialTrainer(env=env, agents=agent, cfg={"timesteps": 30, "headless": True, "disable_progressbar": True,
                                                  "close_environment_at_exit": False}).train()
    env.close()
    after = list(policy.parameters())
    assert any(not torch.equal(b, a) for b, a in zip(before, after, strict=True))  # it learned


def test_torchrl_pettingzoo_wrapper_passes_check_env_specs_and_feeds_float32_networks():
    torch = pytest.importorskip("torch")
    pytest.importorskip("torchrl")
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper
    from torchrl.envs.utils import check_env_specs

    env = PettingZooWrapper(parallel_env("smoke", seed=1), return_state=True)
    check_env_specs(env)
    td = env.rollout(25)  # past smoke's 20-slot time limit: the rollout stops at the truncation
    assert td.batch_size == torch.Size([20]) and td["next", "truncated"][-1].all()
    assert not td["next", "terminated"].any()
    for key in (("uav", "observation"), "state"):
        assert td[key].dtype == torch.float32, key
    assert set(td["uav", "info"].keys()) == {"rate_bps", "violations", "slot"}  # kept from reset on
    slots = td["uav", "info", "slot"][:, 0].tolist()  # the slot each observation is for, as TorchRL keeps it
    assert slots == list(range(20)) and td["next", "uav", "info", "slot"][:, 0].tolist() == list(range(1, 21))
    assert (td["next", "uav", "info", "rate_bps"] > 0).all()
    net = torch.nn.Linear(16, 2)  # a default float32 layer, no DoubleToFloat transform
    assert net(td["uav", "observation"]).shape == (20, 2, 2)


# A peer's data path (docs/analysis.md): nothing from pfdrl, only mcap, mcap-protobuf-support and pandas.
PEER_SNIPPET = '''
import pandas as pd
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def read_pfdrl_log(path):
    """(slots, users): one row per slot per UAV and per slot per user, positions in metres."""
    slots, users = [], []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        run = next(m.metadata for m in reader.iter_metadata() if m.name == "pfdrl.run")
        origin_ns = int(run.get("log_time_origin_ns", "0"))  # log_time - origin = simulated time
        for _, channel, message, step in reader.iter_decoded_messages(topics=["/pfdrl/step"]):
            units_per_m = round(1 / float(channel.metadata["position_m_per_unit"]))  # 10: logged in decimetres
            time_s = (message.log_time - origin_ns) / 1e9
            for n in range(len(step.reward)):
                slots.append({
                    "episode": step.episode, "t": step.t, "time_s": time_s, "uav": n,
                    "x_m": step.uav_xy[2 * n] / units_per_m, "y_m": step.uav_xy[2 * n + 1] / units_per_m,
                    "action_x": step.action[2 * n], "action_y": step.action[2 * n + 1],
                    "reward": step.reward[n], "rate_bps": step.rate_bps[n],
                    "users_served": sum(1 for s in step.served if s == n),
                    "energy_flight_j": step.energy_flight_j[n], "energy_compute_j": step.energy_compute_j[n],
                    "violations": step.violations[n],
                })
            for u, served_by in enumerate(step.served):
                users.append({
                    "episode": step.episode, "t": step.t, "user": u,
                    "x_m": step.user_xy[2 * u] / units_per_m, "y_m": step.user_xy[2 * u + 1] / units_per_m,
                    "served_by": served_by,  # the serving UAV, -1 = unserved
                })
    return pd.DataFrame(slots), pd.DataFrame(users)
'''

FORMAT_1_LOG = Path(__file__).parent / "data" / "paper45-nearest-seed7-zen1.mcap"  # pfdrl 0.1, counts from 0


def test_the_peer_snippet_is_the_code_docs_analysis_md_shows():
    """The code a reader copies from docs/analysis.md is the code the next test runs."""
    doc = (Path(__file__).parents[1] / "docs" / "analysis.md").read_text(encoding="utf-8")
    section = doc.split("## Reading a log without pfdrl\n", 1)[1]
    block = section.split("```python\n", 1)[1].split("```", 1)[0]
    assert block.strip() == PEER_SNIPPET.strip()


@pytest.mark.parametrize("which", ["now", "pfdrl 0.1"])
def test_a_peer_reads_a_log_into_pandas_with_the_stock_readers_alone(tmp_path, which):
    pd = pytest.importorskip("pandas")
    from pfdrl_cli.analysis import load_run
    from pfdrl_cli.analysis.export import tables
    from pfdrl_cli.cli import main
    from pfdrl_cli.record import open_log

    if which == "now":
        path = tmp_path / "run" / "run.mcap"
        assert main(["evaluate", "--policy", "nearest", "--scenario", "smoke", "--episodes", "2", "--seed", "4",
                     "--out", str(path.parent), "--json"]) == 0
    else:
        path = FORMAT_1_LOG
    space: dict = {}
    exec(compile(PEER_SNIPPET, "docs/analysis.md", "exec"), space)  # noqa: S102 - the doc's snippet, as a peer runs it
    slots, users = space["read_pfdrl_log"](path)
    run = load_run(path)
    sc = run.scenario
    # the tidy table pfdrl itself exports, value for value (positions in metres at the logged precision)
    want = pd.DataFrame(tables(run)["slots"])
    got = slots[want.columns].sort_values(["episode", "t", "uav"]).reset_index(drop=True)
    assert len(got) == len(want) == len(run.recorded_episodes) * sc.episode_slots * sc.num_uavs
    for col in want.columns:
        np.testing.assert_array_equal(got[col].to_numpy(np.float64), want[col].to_numpy(np.float64), err_msg=col)
    assert slots["x_m"].between(0, sc.area_m).all() and slots["x_m"].max() > 1.0  # metres, not decimetres
    np.testing.assert_array_equal(slots["time_s"], (slots["episode"] * sc.episode_slots + slots["t"]) * sc.slot_s)
    k = run.recorded_episodes[-1]
    st = open_log(path).steps(k, raw=True)  # user positions as logged: decimetres
    mine = users[users["episode"] == k].sort_values(["t", "user"])
    np.testing.assert_array_equal(mine[["x_m", "y_m"]].to_numpy().reshape(st["user_xy"].shape), st["user_xy"] / 10)
    np.testing.assert_array_equal(mine["served_by"].to_numpy().reshape(st["served"].shape), st["served"])
