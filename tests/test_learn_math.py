"""The learner's math against the paper's equations, recomputed with plain per-agent torch ops."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from pfdrl_cli.errors import DataError
from pfdrl_cli.learn import LearnerConfig, StackedMaddpg, greedy_policy
from pfdrl_cli.learn.buffer import Batch
from pfdrl_cli.sim import physics

N, M = 3, 4  # 3 agents exercise the joint-action masking better than 2
OBS_INDEX = physics.observation_index(N, M)
S = 2 * N + 2 * M


def make(seeds: tuple[int, ...] = (0,), fill: int = 300, data_seed: int = 7, **kw: object) -> StackedMaddpg:
    cfg = LearnerConfig.from_preset("smoke", **{"warmup_steps": 0, "update_every": 1, "hidden": (16, 16), **kw})
    learner = StackedMaddpg(cfg, OBS_INDEX, S, seeds=seeds)
    rng = np.random.default_rng(data_seed)
    R = len(seeds)
    one = (rng.uniform(-1, 1, (fill, S)), rng.uniform(-1, 1, (fill, N, 2)), rng.normal(size=(fill, N)),
           rng.uniform(-1, 1, (fill, S)), rng.uniform(size=fill) < 0.1)
    learner.observe(*(np.broadcast_to(x, (R,) + x.shape) for x in one))  # the same data in every run
    return learner


def train(learner: StackedMaddpg, rounds: int) -> None:
    for _ in range(rounds):
        assert learner.maybe_update(1) is not None


def layer_params(sd: dict[str, torch.Tensor], name: str, r: int, n: int) -> list[tuple[torch.Tensor, torch.Tensor]]:
    k = 1 + max(int(key.rsplit("w", 1)[1]) for key in sd if key.startswith(f"{name}.w"))
    return [(sd[f"{name}.w{i}"][r, n], sd[f"{name}.b{i}"][r, n]) for i in range(k)]


def mlp(params: list[tuple[torch.Tensor, torch.Tensor]], x: torch.Tensor) -> torch.Tensor:
    for i, (w, b) in enumerate(params):
        x = x @ w + b
        if i < len(params) - 1:
            x = torch.relu(x)
    return x


def hand_losses(sd: dict[str, torch.Tensor], batch: Batch, gamma: float, r: int = 0,
                actor_reg: float = 0.0) -> tuple[list[float], list[float]]:
    """Eqs 9-11 with a loop over agents, from the state dict alone (plus openai/maddpg's p_reg)."""
    s, a, rew, s2, term = (t[r] for t in (batch.state, batch.action, batch.reward, batch.next_state, batch.terminated))
    idx = torch.as_tensor(OBS_INDEX)
    a2 = [torch.tanh(mlp(layer_params(sd, "actor.target", r, j), s2[:, idx[j]])) for j in range(N)]
    critic, actor = [], []
    for n in range(N):
        q2 = mlp(layer_params(sd, "critic.target", r, n), torch.cat([s2, *a2], 1))[:, 0]
        y = rew[:, n] + gamma * (1 - term) * q2  # eq 9
        q = mlp(layer_params(sd, "critic.eval", r, n), torch.cat([s, a.reshape(len(s), -1)], 1))[:, 0]
        critic.append(float(((y - q) ** 2).mean()))  # eq 10
        acts = [a[:, j] for j in range(N)]
        h = mlp(layer_params(sd, "actor.eval", r, n), s[:, idx[n]])
        acts[n] = torch.tanh(h)
        q_pi = mlp(layer_params(sd, "critic.eval", r, n), torch.cat([s, *acts], 1))
        actor.append(float(-q_pi.mean() + actor_reg * (h**2).mean()))  # eq 11 + regulariser
    return critic, actor


def sample(learner: StackedMaddpg, seed: int = 3) -> tuple[Batch, dict[str, torch.Tensor]]:
    idx = torch.as_tensor(np.random.default_rng(seed).integers(0, len(learner.buffer), (learner.R, 64)))
    batch = learner.buffer.sample(idx)
    batch = Batch(**{f.name: getattr(batch, f.name).clone() for f in dataclasses.fields(batch)})
    return batch, learner._prepare(batch)


def test_critic_and_actor_losses_equal_eqs_9_to_11_per_agent() -> None:
    learner = make(seeds=(0, 1))
    train(learner, 5)  # targets differ from eval nets
    batch, x = sample(learner)
    critic, actor = learner._losses(learner.theta.layers, learner.mu, x)
    for r in range(2):
        want_c, want_a = hand_losses(learner.state_dict(), batch, learner.config.gamma, r, learner.config.actor_reg)
        np.testing.assert_allclose(critic.view(2, N)[r].detach().numpy(), want_c, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(actor.view(2, N)[r].detach().numpy(), want_a, rtol=1e-5, atol=1e-6)


def actor_grad(learner: StackedMaddpg, x: dict[str, torch.Tensor]) -> torch.Tensor:
    _, actor = learner._losses(learner.theta.layers, learner.mu, x)
    return torch.autograd.grad(actor.sum(), learner.theta.leaves())[0]  # w0 of every actor [G, D, H]



def test_actor_gradient_of_agent_n_flows_only_through_critic_n() -> None:
    learner = make()
    train(learner, 2)
    _, x = sample(learner)
    before = actor_grad(learner, x)
    n, j = 0, 2
    with torch.no_grad():
        learner.mu.flat[j] += 0.3 * torch.randn(learner.mu.flat.shape[1])  # perturb critic j only
    after = actor_grad(learner, x)
    assert torch.equal(before[n], after[n]) and torch.equal(before[1], after[1])
    assert not torch.allclose(before[j], after[j])
    # the actor loss gives the critics no gradient at all
    _, actor = learner._losses(learner.theta.layers, learner.mu, x)
    grads = torch.autograd.grad(actor.sum(), learner.mu.leaves(), allow_unused=True)
    assert all(g is None or not g.any() for g in grads)


def test_fedavg_equals_the_weighted_sum_by_hand() -> None:
    learner = make(seeds=(0, 5))
    train(learner, 2)
    p = learner.theta.flat.detach()
    got = learner.fedavg(p).view(2, N, -1)
    for r in range(2):
        want = sum(p[r * N + n] / N for n in range(N))  # rho_n = 1/N (eq 14)
        for n in range(N):
            torch.testing.assert_close(got[r, n], want, rtol=1e-6, atol=1e-7)
    assert not torch.allclose(got[0, 0], got[1, 0])  # aggregation stays within a run
    assert torch.allclose(learner.rho(), torch.full((2, N), 1 / N))
    assert torch.allclose(make(rho="buffer").rho(), torch.full((1, N), 1 / N))  # shared buffer: equal counts


def test_target_update_follows_eqs_12_13_and_algorithm_1() -> None:
    tau, alpha = 0.01, 0.7
    for algo, personalize in (("maddpg", "target"), ("f-maddpg", "target"), ("pf-maddpg", "target"),
                              ("pf-maddpg", "eval")):
        learner = make(algo=algo, personalize=personalize, alpha=alpha, tau=tau)
        train(learner, 3)
        theta, mu = learner.theta.flat.detach().clone(), learner.mu.flat.detach().clone()
        theta_t, mu_t = learner.theta_target.clone(), learner.mu_target.clone()
        _, x = sample(learner)
        learner._targets_and_aggregation(True, x)
        g_theta, g_mu = theta.mean(0, keepdim=True), mu.mean(0, keepdim=True)
        if algo == "maddpg":
            src_theta, src_mu, eval_theta = theta, mu, theta
        elif algo == "f-maddpg":
            src_theta, src_mu, eval_theta = g_theta.expand_as(theta), g_mu.expand_as(mu), g_theta.expand_as(theta)
        else:
            star_theta, star_mu = alpha * theta + (1 - alpha) * g_theta, alpha * mu + (1 - alpha) * g_mu
            src_theta, src_mu = star_theta, star_mu
            eval_theta = theta if personalize == "target" else star_theta
        torch.testing.assert_close(learner.theta_target, tau * src_theta + (1 - tau) * theta_t, rtol=1e-6, atol=1e-7)
        torch.testing.assert_close(learner.mu_target, tau * src_mu + (1 - tau) * mu_t, rtol=1e-6, atol=1e-7)
        torch.testing.assert_close(learner.theta.flat.detach(), eval_theta, rtol=1e-6, atol=1e-7)


def same(a: StackedMaddpg, b: StackedMaddpg) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    keys = [k for k in sa if not k.startswith(("meta.", "counter.comm", "counter.aggregations", "alpha"))]
    return all(torch.equal(sa[k], sb[k]) for k in keys)


@pytest.mark.parametrize("personalize", ["target", "eval"])
def test_alpha_one_is_maddpg_bit_for_bit(personalize: str) -> None:
    base = make(algo="maddpg")
    pf = make(algo="pf-maddpg", alpha=1.0, personalize=personalize)
    train(base, 6)
    train(pf, 6)
    assert pf.counters["aggregations"] == 6
    assert same(base, pf)


def test_alpha_zero_with_eval_personalisation_is_f_maddpg() -> None:
    f = make(algo="f-maddpg")
    pf = make(algo="pf-maddpg", alpha=0.0, personalize="eval")
    train(f, 6)
    train(pf, 6)
    assert same(f, pf)
    assert not same(f, make(algo="maddpg"))


def test_stacked_runs_equal_each_run_alone() -> None:
    # Same data in every run; the runs differ by seed (init and sampling).
    for algo in ("maddpg", "pf-maddpg", "apf-maddpg"):
        stacked = make(seeds=(3, 11), algo=algo)
        train(stacked, 5)
        sd = stacked.state_dict()
        for r, seed in enumerate((3, 11)):
            alone = make(seeds=(seed,), algo=algo)
            train(alone, 5)
            sa = alone.state_dict()
            for k, v in sa.items():
                if k.startswith(("actor.", "critic.", "adam.")) and v.dim() >= 2:
                    assert torch.equal(sd[k][r], v[0]), (algo, k)
            assert torch.equal(sd["alpha"][r], sa["alpha"][0])


def test_same_seed_same_updates_and_different_seed_differs() -> None:
    a, b, c = make(seeds=(1,)), make(seeds=(1,)), make(seeds=(2,))
    for learner in (a, b, c):
        train(learner, 4)
    assert same(a, b) and not same(a, c)


def test_state_dict_round_trip_through_safetensors_is_bit_exact() -> None:
    a = make(seeds=(0, 1), algo="apf-maddpg")
    train(a, 4)
    blob = st_save(a.state_dict(include_buffer=True))
    b = StackedMaddpg.from_state_dict(st_load(blob))
    assert same(a, b)
    assert b.counters == a.counters and b.config == a.config
    train(a, 3)
    train(b, 3)  # resumed training continues identically (buffer, Adam, sampler all restored)
    assert same(a, b)
    # a fresh learner with the same sizes loads it too; a mismatched one is a DataError
    c = make(seeds=(0, 1), algo="apf-maddpg")
    c.load_state_dict(st_load(st_save(a.state_dict())))
    assert torch.equal(c.theta.flat, a.theta.flat)
    with pytest.raises(DataError):
        make(seeds=(0,)).load_state_dict(a.state_dict())


def test_apf_alpha_stays_in_unit_interval_and_moves() -> None:
    learner = make(algo="apf-maddpg", alpha_init=0.5, apf_lr=0.05)
    for _ in range(10):
        m = learner.maybe_update(1)
    assert m is not None
    assert m["alpha"].shape == (1, N)
    assert np.all((m["alpha"] >= 0) & (m["alpha"] <= 1)) and not np.allclose(m["alpha"], 0.5)


def test_metrics_cadence_and_comm_bytes() -> None:
    learner = make(algo="f-maddpg", update_every=4, updates_per_step=2, aggregate_every=2, warmup_steps=8)
    assert learner.maybe_update(4) is None  # warmup
    assert learner.maybe_update(9) is None  # not a multiple of update_every
    m1, m2 = learner.maybe_update(12), learner.maybe_update(16)
    assert m1 is not None and m2 is not None
    assert (m1["updates"], m1["aggregated"], m1["comm_bytes"]) == (2, False, 0)
    per_agent = 4 * (learner.actor_layout.per_net + learner.critic_layout.per_net)
    assert m2["aggregated"] and m2["comm_bytes"] == 2 * N * per_agent
    assert m2["critic_loss"].shape == (1, N) and np.all(np.isfinite(m2["actor_loss"]))
    assert learner.counters["updates"] == 4


def test_per_agent_gradient_clip_matches_clip_grad_norm() -> None:
    learner = make()
    g = torch.randn(N, learner.actor_layout.row) * torch.tensor([[0.1], [3.0], [10.0]])
    want = []
    for n in range(N):
        p = torch.nn.Parameter(torch.zeros(g.shape[1]))
        p.grad = g[n].clone()
        torch.nn.utils.clip_grad_norm_([p], 0.5)
        want.append(p.grad)
    learner._clip_per_agent(g)
    torch.testing.assert_close(g, torch.stack(want), rtol=1e-6, atol=1e-8)


def test_act_shapes_noise_and_greedy_policy() -> None:
    learner = make(seeds=(0, 1))
    obs = np.random.default_rng(0).uniform(-1, 1, (2, 5, N, 2 * N + 2 * M))
    a0 = learner.act(obs)
    assert a0.shape == (2, 5, N, 2) and a0.dtype == np.float32 and np.all(np.abs(a0) <= 1)
    assert np.array_equal(a0, learner.act(obs))
    noisy = learner.act(obs, 0.3, np.random.default_rng(1))
    assert np.array_equal(noisy, learner.act(obs, 0.3, np.random.default_rng(1))) and not np.array_equal(noisy, a0)
    per_run = learner.act(obs, 0.3, [np.random.default_rng(1), np.random.default_rng(2)])
    assert per_run.shape == a0.shape
    u = learner.act(obs, 0.0, np.random.default_rng(0), uniform=True)
    assert np.all(np.abs(u) <= 1) and not np.array_equal(u, a0)
    for r in range(2):
        pol = greedy_policy(learner.state_dict(), run=r)
        np.testing.assert_allclose(pol(obs[r]), a0[r], rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="obs must have shape"):
        learner.act(obs[0])


def test_check_finite_names_the_first_bad_tensor() -> None:
    learner = make()
    train(learner, 1)
    assert learner.check_finite() is None
    with torch.no_grad():
        learner.mu_target[1, 3] = float("nan")
    assert learner.check_finite() == "critic.target"
