"""Recording cost: encodings side by side, and --record all vs summary.

    python benchmarks/record_bench.py [--episodes 48] [--envs 16] [--repeats 3]

Prints, in one run on the same data (a nearest-policy batch at paper-45, N = 4, M = 45):
  1. per-slot encodings: encode throughput (msg/s), raw bytes per message, and bytes per slot in
     an MCAP file with zstd chunks flushed per batch (the writer's real layout, wall-clock
     publish times), plus the combined encode + MCAP write throughput;
  2. the wall-time overhead of recording every slot (`--record all`) against `--record summary`
     on a nearest-policy rollout at paper-45 -- an upper bound for training, which spends far more
     time per slot than a heuristic rollout;
  3. an estimate against training: the measured recording cost per slot next to the cost of one
     MADDPG-sized update (4 agents, 64-64 MLPs, batch 256) -- Algorithm 1 does one per slot.
The figures and the choice they support: docs/log-format.md, "Why protobuf with fixed-point positions (measured)".
"""

from __future__ import annotations

import argparse
import io
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import orjson
from mcap.writer import CompressionType, Writer

from pfdrl_cli.record import RunWriter
from pfdrl_cli.record import schema as S
from pfdrl_cli.record.wire import encode_steps
from pfdrl_cli.rollout import run_policy_episodes
from pfdrl_cli.sim import POLICIES, UavMecEnv, load_scenario


def batch(sc, E: int) -> dict[str, np.ndarray]:
    env = UavMecEnv(sc, E, seed=0)
    obs = env.reset()
    rng = np.random.default_rng(0)
    keys = [
        "uav_xy",
        "user_xy",
        "action",
        "reward",
        "rate_bps",
        "served",
        "energy_flight_j",
        "energy_compute_j",
        "violations",
    ]
    rows: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    for _ in range(sc.episode_slots):
        a = POLICIES["nearest"](obs, sc, rng).astype(np.float32)
        obs, r, _, info = env.step(a)
        vals = {"uav_xy": env.uav_xy, "user_xy": env.user_xy, "action": a, "reward": r, **info}
        for k in keys:
            rows[k].append(np.array(vals[k]))
    # [E, T, ...] flattened to R = E * T rows in episode order
    return {
        k: np.swapaxes(np.stack(v), 0, 1).reshape((E * sc.episode_slots,) + v[0].shape[1:])
        for k, v in rows.items()
    }


def enc_pb_vectorised(d, ep, t, position_m=S.POSITION_M):
    q = S.quantise_step(
        d["uav_xy"] * (S.POSITION_M / position_m),
        d["user_xy"] * (S.POSITION_M / position_m),
        *(
            d[k]
            for k in [
                "action",
                "reward",
                "rate_bps",
                "served",
                "energy_flight_j",
                "energy_compute_j",
                "violations",
            ]
        ),
    )
    return encode_steps(ep, t, q)


def enc_pb_objects(d, ep, t):
    Step = S.message_classes()["Step"]
    q = S.quantise_step(*(d[k] for k in S.STEP_ARRAYS))
    return [
        Step(
            episode=int(ep[i]), t=int(t[i]), **{k: q[k][i].ravel().tolist() for k in S.STEP_ARRAYS}
        ).SerializeToString()
        for i in range(len(ep))
    ]


def enc_json_fixed(d, ep, t):
    q = S.quantise_step(*(d[k] for k in S.STEP_ARRAYS))
    opt = orjson.OPT_SERIALIZE_NUMPY
    return [
        orjson.dumps(
            {"episode": int(ep[i]), "t": int(t[i]), **{k: q[k][i] for k in S.STEP_ARRAYS}}, option=opt
        )
        for i in range(len(ep))
    ]


def enc_json_full(d, ep, t):
    opt = orjson.OPT_SERIALIZE_NUMPY
    return [
        orjson.dumps(
            {"episode": int(ep[i]), "t": int(t[i]), **{k: d[k][i] for k in S.STEP_ARRAYS}}, option=opt
        )
        for i in range(len(ep))
    ]


def mcap_bytes(msgs: list[bytes], slots_per_flush: int, encoding: str) -> tuple[float, float]:
    """(bytes per slot, seconds) writing msgs as the RunWriter does: zstd chunks, flush per batch."""
    buf = io.BytesIO()
    w = Writer(buf, chunk_size=4 * 1024 * 1024, compression=CompressionType.ZSTD)
    w.start()
    sid = w.register_schema("pfdrl.Step", "protobuf" if encoding == "protobuf" else "jsonschema", b"{}")
    cid = w.register_channel("/pfdrl/step", encoding, sid)
    t0 = time.perf_counter()
    publish = time.time_ns()
    for i, m in enumerate(msgs):
        w.add_message(cid, i * 1_000_000_000, m, publish, i)
        if (i + 1) % slots_per_flush == 0:
            w.flush()
    w.flush()
    dt = time.perf_counter() - t0
    start = len(buf.getvalue())
    w.finish()
    return start / len(msgs), dt


def best_of(fn: Callable[[], list[bytes]], n: int = 3) -> tuple[list[bytes], float]:
    out, best = [], float("inf")
    for _ in range(n):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return out, best


def rollout_time(sc, record: str, episodes: int, envs: int) -> tuple[float, float, float]:
    """(wall s, CPU s, wall s inside write_episodes) of a recorded nearest-policy rollout."""
    with tempfile.TemporaryDirectory() as tmp:
        rng = np.random.default_rng(0)
        in_writer = 0.0
        t0, c0 = time.perf_counter(), time.process_time()
        with RunWriter(
            Path(tmp) / "run.mcap",
            scenario=sc,
            algo="nearest",
            seed=0,
            config={},
            command="bench",
            record=record,
        ) as w:
            write = w.write_episodes

            def timed(buf, wall_s):
                nonlocal in_writer
                t = time.perf_counter()
                out = write(buf, wall_s)
                in_writer += time.perf_counter() - t
                return out

            w.write_episodes = timed  # type: ignore[method-assign]
            for _ in run_policy_episodes(
                sc,
                lambda o, t: POLICIES["nearest"](o, sc, rng),
                episodes=episodes,
                num_envs=envs,
                seed=0,
                writer=w,
            ):
                pass
        return time.perf_counter() - t0, time.process_time() - c0, in_writer


def update_cost_s(sc, repeats: int = 20) -> float | None:
    """Seconds for one MADDPG-sized update of all agents (a stand-in for a training slot)."""
    try:
        import torch
    except ImportError:
        return None
    torch.manual_seed(0)
    torch.set_num_threads(1)  # a shared machine: one thread gives a stable, pessimistic-for-us cost
    N, obs, state, B = sc.num_uavs, sc.obs_dim, sc.state_dim, 256

    def mlp(i, o):
        return torch.nn.Sequential(
            torch.nn.Linear(i, 64),
            torch.nn.ReLU(),
            torch.nn.Linear(64, 64),
            torch.nn.ReLU(),
            torch.nn.Linear(64, o),
        )

    actors = [mlp(obs, 2) for _ in range(N)]
    critics = [mlp(state + 2 * N, 1) for _ in range(N)]
    targets = [mlp(state + 2 * N, 1) for _ in range(N)]
    opt = torch.optim.Adam([p for m in actors + critics for p in m.parameters()], lr=1e-3)
    o = torch.randn(B, N, obs)
    s = torch.randn(B, state)
    a = torch.randn(B, 2 * N)

    def step():
        loss = 0
        for n in range(N):
            with torch.no_grad():
                y = targets[n](torch.cat([s, a], 1))
            loss = loss + ((critics[n](torch.cat([s, a], 1)) - y) ** 2).mean()
            acts = [torch.tanh(actors[k](o[:, k])) for k in range(N)]
            loss = loss - critics[n](torch.cat([s] + acts, 1)).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()

    step()
    t0 = time.perf_counter()
    for _ in range(repeats):
        step()
    return (time.perf_counter() - t0) / repeats


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=48)
    ap.add_argument("--envs", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    sc = load_scenario("paper-45")
    E, T = args.envs, sc.episode_slots
    d = batch(sc, E)
    R = E * T
    ep, t = np.repeat(np.arange(E), T), np.tile(np.arange(T), E)
    print(
        f"scenario paper-45: N={sc.num_uavs}, M={sc.num_users}; {R} slots of a nearest-policy batch (E={E})\n"
    )
    print(f"{'encoding':46s} {'encode msg/s':>12s} {'raw B/msg':>9s} {'B/slot':>7s} {'enc+write msg/s':>15s}")
    rows = [
        ("protobuf, numpy wire encoder (chosen, dm)", lambda: enc_pb_vectorised(d, ep, t), "protobuf"),
        ("protobuf, upb message objects (same bytes)", lambda: enc_pb_objects(d, ep, t), "protobuf"),
        ("protobuf, numpy, positions in cm", lambda: enc_pb_vectorised(d, ep, t, 0.01), "protobuf"),
        ("JSON (orjson), same fixed-point/float32", lambda: enc_json_fixed(d, ep, t), "json"),
        ("JSON (orjson), full-precision float64", lambda: enc_json_full(d, ep, t), "json"),
    ]
    results = {}
    for name, fn, encoding in rows:
        msgs, enc_s = best_of(fn)
        b_slot, write_s = mcap_bytes(msgs, T * E, encoding)
        results[name] = (R / enc_s, b_slot)
        print(
            f"{name:46s} {R / enc_s:12,.0f} {np.mean([len(m) for m in msgs]):9.1f} {b_slot:7.1f} "
            f"{R / (enc_s + write_s):15,.0f}"
        )
    chosen, js = results[rows[0][0]], results[rows[3][0]]
    print(
        f"\nchosen vs JSON (same precision): {chosen[0] / js[0]:.1f}x the encode rate, "
        f"{chosen[1] / js[1]:.2f}x the bytes per slot"
    )

    print(
        f"\nrollout overhead, nearest policy at paper-45, {args.episodes} episodes, E={E} "
        f"(best of {args.repeats}, interleaved):"
    )
    runs: dict[str, list[tuple[float, float, float]]] = {"summary": [], "all": []}
    for _ in range(args.repeats):
        for mode in ("summary", "all"):
            runs[mode].append(rollout_time(sc, mode, args.episodes, E))
    slots = args.episodes * T
    best = {m: min(runs[m]) for m in runs}  # the run with the least wall time (least disturbed)
    for m in ("summary", "all"):
        wall, cpu, wr = best[m]
        print(
            f"  --record {m:8s}: wall {wall:6.3f} s ({wall / slots * 1e6:6.1f} us/slot), CPU {cpu:6.3f} s, "
            f"in write_episodes {wr:6.3f} s; median wall {statistics.median(r[0] for r in runs[m]):.3f} s"
        )
    (ws, cs, _), (wa, ca, _) = best["summary"], best["all"]
    per_slot = (min(r[2] for r in runs["all"]) - min(r[2] for r in runs["summary"])) / slots
    print(
        f"  overhead of recording every slot: wall {(wa / ws - 1) * 100:+5.1f} %, "
        f"CPU {(ca / cs - 1) * 100:+5.1f} %, "
        f"writer time {per_slot * slots / ws * 100:5.1f} % of the summary-mode wall time "
        f"({per_slot * 1e6:.1f} us per slot)"
    )
    upd = update_cost_s(sc)
    if upd is not None:
        print(
            f"\ntraining estimate: one MADDPG-sized update of {sc.num_uavs} agents (batch 256, 1 thread) = "
            f"{upd * 1e3:.2f} ms; at Algorithm 1's one update per slot, recording every slot adds "
            f"{per_slot / upd * 100:.2f} % (training also steps the env, so the true share is smaller)"
        )


if __name__ == "__main__":
    main()
