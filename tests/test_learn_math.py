"""The learner's math against the paper's equations, recomputed with plain per-agent torch ops."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from pfdrl_cli.errors import DataError
from pfdrl_cli.learn import LearnerConfig, StackedMaddpg, greedy_policy, nets
from pfdrl_cli.learn.buffer import Batch
from pfdrl_cli.sim import physics

N, M = 3, 4  # 3 agents exercise the joint-action masking better than 2
OBS_INDEX = physics.observation_index(N, M)
S = 2 * N + 2 * M
T = 20  # the episode length time_input slot measures t against


def make(seeds: tuple[int, ...] = (0,), fill: int = 300, data_seed: int = 7, **kw: object) -> StackedMaddpg:
    # The update math on synthetic data: eq 7's rewards as given (no shaping potential to pass)
    # and raw inputs unless a test asks for another encoding.
    cfg = LearnerConfig.from_preset("smoke", **{"warmup_steps": 0, "update_every": 1, "hidden": (16, 16),
                                               "shaping": "none", "obs_encoding": "raw", **kw})
    learner = StackedMaddpg(cfg, OBS_INDEX, S, seeds=seeds, episode_slots=T)
    rng = np.random.default_rng(data_seed)
    R = len(seeds)
    if not fill:
        return learner
    one = (rng.uniform(-1, 1, (fill, S)), rng.uniform(-1, 1, (fill, N, 2)), rng.normal(size=(fill, N)),
           rng.uniform(-1, 1, (fill, S)), rng.uniform(size=fill) < 0.1)
    if learner.time:  # transitions at every slot 0 .. T - 1, each with a one-step or a k-step next state
        learner.buffer.add(*(np.broadcast_to(x, (R,) + x.shape) for x in one), rng.integers(1, 3, (R, fill)),
                           rng.integers(0, T, (R, fill)))
        return learner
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


def hand_ego(o: torch.Tensor) -> torch.Tensor:
    """The ego encoding written out per sample: own, others - own, users - own nearest first."""
    out = []
    for row in o.tolist():
        own = row[:2]
        others = [v - own[i % 2] for i, v in enumerate(row[2 : 2 * N])]
        users = [(row[2 * N + 2 * m] - own[0], row[2 * N + 2 * m + 1] - own[1]) for m in range(M)]
        users.sort(key=lambda u: u[0] ** 2 + u[1] ** 2)
        out.append(own + others + [c for u in users for c in u])
    return torch.tensor(out, dtype=o.dtype)


def hand_losses(sd: dict[str, torch.Tensor], batch: Batch, gamma: float, r: int = 0,
                actor_reg: float = 0.0, encoding: str = "raw", timed: bool = False) -> tuple[list[float], list[float]]:
    """Eqs 9-11 with a loop over agents, from the state dict alone (plus openai/maddpg's p_reg).

    With the ego encoding, actor n and critic n both see encode(o_n) instead of o_n and s, and
    critic n's action input is own first: (a_n, a_j for j != n in index order). `timed`
    (time_input slot): every actor and critic input also ends with t / T, the state's slot t and
    next state's t + steps (a k-step target: gamma^k).
    """
    s, a, rew, s2, term, steps = (t[r] for t in (batch.state, batch.action, batch.reward, batch.next_state,
                                                 batch.terminated, batch.steps))
    idx = torch.as_tensor(OBS_INDEX)
    enc = hand_ego if encoding == "ego" else (lambda o: o)
    obs = [enc(s[:, idx[j]]) for j in range(N)]
    obs2 = [enc(s2[:, idx[j]]) for j in range(N)]
    if timed:
        t, t2 = (batch.slot[r] / T)[:, None], ((batch.slot[r] + steps) / T)[:, None]
        obs, obs2 = [torch.cat([o, t], 1) for o in obs], [torch.cat([o, t2], 1) for o in obs2]
        s, s2 = torch.cat([s, t], 1), torch.cat([s2, t2], 1)
    a2 = [torch.tanh(mlp(layer_params(sd, "actor.target", r, j), obs2[j])) for j in range(N)]
    critic, actor = [], []
    for n in range(N):
        view, view2 = (obs[n], obs2[n]) if encoding == "ego" else (s, s2)

        def joint(acts: list[torch.Tensor], n: int = n) -> list[torch.Tensor]:
            return [acts[n]] + [acts[j] for j in range(N) if j != n] if encoding == "ego" else acts

        q2 = mlp(layer_params(sd, "critic.target", r, n), torch.cat([view2, *joint(a2)], 1))[:, 0]
        y = rew[:, n] + gamma**steps * (1 - term) * q2  # eq 9 (k-step: gamma^k)
        q = mlp(layer_params(sd, "critic.eval", r, n), torch.cat([view, *joint([a[:, j] for j in range(N)])], 1))[:, 0]
        critic.append(float(((y - q) ** 2).mean()))  # eq 10
        acts = [a[:, j] for j in range(N)]
        h = mlp(layer_params(sd, "actor.eval", r, n), obs[n])
        acts[n] = torch.tanh(h)
        q_pi = mlp(layer_params(sd, "critic.eval", r, n), torch.cat([view, *joint(acts)], 1))
        actor.append(float(-q_pi.mean() + actor_reg * (h**2).mean()))  # eq 11 + regulariser
    return critic, actor


def sample(learner: StackedMaddpg, seed: int = 3) -> tuple[Batch, dict[str, torch.Tensor]]:
    idx = torch.as_tensor(np.random.default_rng(seed).integers(0, len(learner.buffer), (learner.R, 64)))
    batch = learner.buffer.sample(idx)
    batch = Batch(**{f.name: getattr(batch, f.name).clone() for f in dataclasses.fields(batch) if f.name != "derived"},
                  derived={k: v.clone() for k, v in batch.derived.items()})
    return batch, learner._prepare(batch)


@pytest.mark.parametrize(("encoding", "time_input"), [("raw", "none"), ("ego", "none"), ("raw", "slot"),
                                                      ("ego", "slot")])
def test_critic_and_actor_losses_equal_eqs_9_to_11_per_agent(encoding: str, time_input: str) -> None:
    learner = make(seeds=(0, 1), obs_encoding=encoding, time_input=time_input, n_step=1 if time_input == "none" else 2)
    train(learner, 5)  # targets differ from eval nets
    batch, x = sample(learner)
    if time_input == "slot":  # the sample holds slots 0 .. T - 1 and one- and two-step transitions
        assert len(set(batch.slot.flatten().tolist())) > T // 2 and set(batch.steps.flatten().tolist()) == {1.0, 2.0}
    critic, actor = learner._losses(learner.actor, learner.critic, x)
    for r in range(2):
        want_c, want_a = hand_losses(learner.state_dict(), batch, learner.config.gamma, r,
                                     learner.config.actor_reg, encoding, time_input == "slot")
        np.testing.assert_allclose(critic.view(2, N)[r].detach().numpy(), want_c, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(actor.view(2, N)[r].detach().numpy(), want_a, rtol=1e-5, atol=1e-6)


def actor_grad(learner: StackedMaddpg, x: dict[str, torch.Tensor]) -> torch.Tensor:
    _, actor = learner._losses(learner.actor, learner.critic, x)
    return torch.autograd.grad(actor.sum(), learner.actor.leaves())[0]  # w0 of every actor [G, D, H]


def test_actor_gradient_of_agent_n_flows_only_through_critic_n() -> None:
    learner = make()
    train(learner, 2)
    _, x = sample(learner)
    before = actor_grad(learner, x)
    n, j = 0, 2
    with torch.no_grad():
        learner.critic.flat[j] += 0.3 * torch.randn(learner.critic.flat.shape[1])  # perturb critic j only
    after = actor_grad(learner, x)
    assert torch.equal(before[n], after[n]) and torch.equal(before[1], after[1])
    assert not torch.allclose(before[j], after[j])
    # the actor loss gives the critics no gradient at all
    _, actor = learner._losses(learner.actor, learner.critic, x)
    grads = torch.autograd.grad(actor.sum(), learner.critic.leaves(), allow_unused=True)
    assert all(g is None or not g.any() for g in grads)


def per_agent_gradients(sd: dict[str, torch.Tensor], batch: Batch, cfg: LearnerConfig, r: int,
                        encoding: str) -> list[tuple[list[torch.Tensor], list[torch.Tensor]]]:
    """Each agent's (dL_actor / d actor params, dL_critic / d critic params), [(w_i, b_i) ...] per layer,
    by autograd on its own losses written per agent with plain ops (eqs 9-11, as `hand_losses`)."""
    idx = torch.as_tensor(OBS_INDEX)
    s, a, rew, s2, term, steps = (t[r] for t in (batch.state, batch.action, batch.reward, batch.next_state,
                                                 batch.terminated, batch.steps))
    enc = hand_ego if encoding == "ego" else (lambda o: o)
    obs = [enc(s[:, idx[j]]) for j in range(N)]
    obs2 = [enc(s2[:, idx[j]]) for j in range(N)]
    a2 = [torch.tanh(mlp(layer_params(sd, "actor.target", r, j), obs2[j])) for j in range(N)]
    out = []
    for n in range(N):
        view, view2 = (obs[n], obs2[n]) if encoding == "ego" else (s, s2)

        def joint(acts: list[torch.Tensor], n: int = n) -> list[torch.Tensor]:
            return [acts[n]] + [acts[j] for j in range(N) if j != n] if encoding == "ego" else acts

        q2 = mlp(layer_params(sd, "critic.target", r, n), torch.cat([view2, *joint(a2)], 1))[:, 0]
        y = rew[:, n] + cfg.gamma**steps * (1 - term) * q2  # eq 9 (k-step: gamma^k)
        critic = [(w.clone().requires_grad_(), b.clone().requires_grad_())
                  for w, b in layer_params(sd, "critic.eval", r, n)]
        q = mlp(critic, torch.cat([view, *joint([a[:, j] for j in range(N)])], 1))[:, 0]
        g_critic = torch.autograd.grad(((y - q) ** 2).mean(), [t for wb in critic for t in wb])  # eq 10
        actor = [(w.clone().requires_grad_(), b.clone().requires_grad_())
                 for w, b in layer_params(sd, "actor.eval", r, n)]
        h = mlp(actor, obs[n])
        acts = [a[:, j] for j in range(N)]
        acts[n] = torch.tanh(h)
        frozen = [(w.detach(), b.detach()) for w, b in critic]
        loss = -mlp(frozen, torch.cat([view, *joint(acts)], 1)).mean() + cfg.actor_reg * (h**2).mean()  # eq 11
        g_actor = torch.autograd.grad(loss, [t for wb in actor for t in wb])
        out.append((list(g_actor), list(g_critic)))
    return out


@pytest.mark.parametrize("kw", [{"obs_encoding": "raw"}, {"obs_encoding": "ego"},
                                {"obs_encoding": "ego", "actor_reg": 0.0}, {"obs_encoding": "raw", "hidden": (8,)},
                                {"obs_encoding": "ego", "hidden": (8, 6, 4)}, {"obs_encoding": "raw", "n_step": 3}])
def test_stacked_gradients_equal_each_agents_own_autograd_gradients(kw: dict[str, object]) -> None:
    # The stacked step differentiates the sum of all R x N agents' losses once, through the
    # per-layer leaves of the flat parameters; the reference is each agent's two losses written
    # alone with plain per-agent ops and differentiated alone.
    seeds = (0, 1, 2)
    learner = make(seeds=seeds, fill=0, **kw)
    R, rng = len(seeds), np.random.default_rng(7)
    # stored straight into the buffer (observe would hold n-step transitions back), with
    # k-step horizons of 1-3 slots when n_step > 1
    steps = rng.integers(1, 4, (R, 300)) if learner.config.n_step > 1 else np.ones((R, 300))
    learner.buffer.add(rng.uniform(-1, 1, (R, 300, S)), rng.uniform(-1, 1, (R, 300, N, 2)),
                       rng.normal(size=(R, 300, N)), rng.uniform(-1, 1, (R, 300, S)),
                       rng.uniform(size=(R, 300)) < 0.1, steps.astype(np.float32))
    train(learner, 3)  # targets differ from eval nets, Adam has moved the weights
    batch, x = sample(learner)
    for stack in (learner.actor, learner.critic):  # a gradient the step fails to write cannot pass
        stack.grad[:, : stack.layout.per_net] = float("nan")
    learner._gradients(learner.actor, learner.critic, x)
    sd = learner.state_dict()
    got_actor = nets.views(learner.actor.grad, learner.actor_layout)
    got_critic = nets.views(learner.critic.grad, learner.critic_layout)
    for stack in (learner.actor, learner.critic):  # the rows' padding stays 0 (Adam leaves it at 0)
        assert not stack.grad[:, stack.layout.per_net :].any()
    for r in range(R):
        for n, (g_actor, g_critic) in enumerate(per_agent_gradients(sd, batch, learner.config, r, kw["obs_encoding"])):
            g = r * N + n
            for got, want in ((got_actor, g_actor), (got_critic, g_critic)):
                assert len(want) == 2 * len(got)
                for i, (w, b) in enumerate(got):  # w_i [in, out], b_i [out] of network g
                    torch.testing.assert_close(w[g], want[2 * i], rtol=1e-4, atol=1e-6)
                    torch.testing.assert_close(b[g, 0], want[2 * i + 1], rtol=1e-4, atol=1e-6)


def test_fedavg_equals_the_weighted_sum_by_hand() -> None:
    learner = make(seeds=(0, 5))
    train(learner, 2)
    p = learner.actor.flat.detach()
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
    for algo, personalize in (("maddpg", "target-update"), ("f-maddpg", "target-update"),
                              ("pf-maddpg", "target-update"), ("pf-maddpg", "replace-local"),
                              ("apf-maddpg", "target-update"), ("fedprox-maddpg", "target-update")):
        learner = make(algo=algo, personalize=personalize, alpha=alpha, tau=tau, apf_lr=0.05)
        train(learner, 3)
        theta, mu = learner.actor.flat.detach().clone(), learner.critic.flat.detach().clone()
        theta_t, mu_t = learner.actor_target.clone(), learner.critic_target.clone()
        # apf-maddpg: each agent's own alpha_n as it was before this round's alpha step
        a = learner.rule.alpha.clone().reshape(-1, 1) if algo == "apf-maddpg" else alpha
        _, x = sample(learner)
        learner._target_update(learner.rule.federated, x)
        g_theta, g_mu = theta.mean(0, keepdim=True), mu.mean(0, keepdim=True)
        if algo == "maddpg":
            src_theta, src_mu, eval_theta = theta, mu, theta
        elif algo in ("f-maddpg", "fedprox-maddpg"):
            src_theta, src_mu, eval_theta = g_theta.expand_as(theta), g_mu.expand_as(mu), g_theta.expand_as(theta)
        else:
            star_theta, star_mu = a * theta + (1 - a) * g_theta, a * mu + (1 - a) * g_mu
            src_theta, src_mu = star_theta, star_mu
            eval_theta = theta if personalize == "target-update" else star_theta
        torch.testing.assert_close(learner.actor_target, tau * src_theta + (1 - tau) * theta_t, rtol=1e-6, atol=1e-7)
        torch.testing.assert_close(learner.critic_target, tau * src_mu + (1 - tau) * mu_t, rtol=1e-6, atol=1e-7)
        torch.testing.assert_close(learner.actor.flat.detach(), eval_theta, rtol=1e-6, atol=1e-7)
        if algo == "apf-maddpg":
            assert not torch.equal(learner.rule.alpha.reshape(-1, 1), a)  # its step came after the mix
        if algo == "fedprox-maddpg":  # the proximal anchor is the model just distributed
            assert torch.equal(learner.rule.anchor_actor, learner.actor.flat.detach())


def same(a: StackedMaddpg, b: StackedMaddpg) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    keys = [k for k in sa if k.startswith(("actor.", "critic.", "adam.", "rng.", "counter.updates"))]
    return all(torch.equal(sa[k], sb[k]) for k in keys)


@pytest.mark.parametrize("personalize", ["target-update", "replace-local"])
def test_alpha_one_is_maddpg_bit_for_bit(personalize: str) -> None:
    base = make(algo="maddpg")
    pf = make(algo="pf-maddpg", alpha=1.0, personalize=personalize)
    train(base, 6)
    train(pf, 6)
    assert pf.counters["aggregations"] == 6
    assert same(base, pf)


def test_alpha_zero_with_eval_personalisation_is_f_maddpg() -> None:
    f = make(algo="f-maddpg")
    pf = make(algo="pf-maddpg", alpha=0.0, personalize="replace-local")
    train(f, 6)
    train(pf, 6)
    assert same(f, pf)
    assert not same(f, make(algo="maddpg"))


def test_stacked_runs_equal_each_run_alone() -> None:
    # Same data in every run; the runs differ by seed (init and sampling): every run's numbers
    # are the same bits stacked with the others as alone.
    seeds = (3, 11, 5, 8, 2)
    for algo in ("maddpg", "pf-maddpg", "apf-maddpg", "fedprox-maddpg"):
        alone = []
        for seed in seeds:
            learner = make(seeds=(seed,), algo=algo)
            train(learner, 5)
            alone.append(learner.state_dict())
        stacked = make(seeds=seeds, algo=algo)
        train(stacked, 5)
        sd = stacked.state_dict()
        for r, sa in enumerate(alone):
            for k, v in sa.items():
                if stacked.per_run(k) and k.startswith(("actor.", "critic.", "adam.", "alpha", "fedprox.")):
                    assert torch.equal(sd[k][r], v[0]), (algo, k)


def test_same_seed_same_updates_and_different_seed_differs() -> None:
    a, b, c = make(seeds=(1,)), make(seeds=(1,)), make(seeds=(2,))
    for learner in (a, b, c):
        train(learner, 4)
    assert same(a, b) and not same(a, c)


def test_state_dict_round_trip_through_safetensors_is_bit_exact() -> None:
    a = make(seeds=(0, 1), algo="apf-maddpg")
    train(a, 4)
    assert "alpha" in a.state_dict()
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
    assert torch.equal(c.actor.flat, a.actor.flat)
    with pytest.raises(DataError):
        make(seeds=(0,)).load_state_dict(a.state_dict())


def test_apf_alpha_stays_in_unit_interval_and_moves() -> None:
    learner = make(algo="apf-maddpg", alpha_init=0.5, apf_lr=0.05)
    for _ in range(10):
        m = learner.maybe_update(1)
    assert m is not None
    alpha = m["alpha"].value
    assert alpha.shape == (1, N) and m["alpha"].reduce == "last"
    assert np.all((alpha >= 0) & (alpha <= 1)) and not np.allclose(alpha, 0.5)


def test_apf_alpha_step_is_the_cosine_descent_step_recomputed_by_autograd() -> None:
    # One update round of apf-maddpg, its alpha step recomputed from the round's own inputs:
    # alpha_n <- clip(alpha_n - eta * (cos(theta_n - theta_g, dL_actor/dtheta*_n)
    #                                  + cos(mu_n - mu_g, dL_critic/dmu*_n)) / 2, 0, 1), with the
    # gradients at the mixed parameters taken by autograd on `_losses` (docs/learners.md, APF).
    learner = make(seeds=(0, 1), algo="apf-maddpg", alpha_init=0.5, apf_lr=0.05)
    train(learner, 2)
    seen = {}
    step = learner.rule.step_alpha

    def spy(rnd, star_theta, star_mu, g_theta, g_mu):
        seen.update(alpha=learner.rule.alpha.clone(), theta=rnd.actor.clone(), mu=rnd.critic.clone(),
                    star=(star_theta.clone(), star_mu.clone()), g=(g_theta.clone(), g_mu.clone()))
        step(rnd, star_theta, star_mu, g_theta, g_mu)

    learner.rule.step_alpha = spy
    prepare = learner._prepare
    learner._prepare = lambda batch: seen.setdefault("xs", []).append(prepare(batch)) or seen["xs"][-1]
    train(learner, 1)
    ts = nets.Stack(learner.actor_layout, seen["star"][0].clone())
    ms = nets.Stack(learner.critic_layout, seen["star"][1].clone(), split_first=learner.state_dim)
    critic, actor = learner._losses(ts, ms, seen["xs"][-1])
    grads = torch.autograd.grad(critic.sum() + actor.sum(), ts.leaves() + ms.leaves())
    n_a = len(ts.leaves())
    for view, g in zip(ts.leaves_of(ts.grad) + ms.leaves_of(ms.grad), grads[:n_a] + grads[n_a:], strict=True):
        view.copy_(g)

    def cosine(d: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        return (d * g).sum(1) / (d.norm(dim=1) * g.norm(dim=1) + 1e-12)

    g_theta, g_mu = seen["g"]
    d_alpha = 0.5 * (cosine(seen["theta"] - g_theta, ts.grad) + cosine(seen["mu"] - g_mu, ms.grad))
    want = (seen["alpha"] - 0.05 * d_alpha.view(2, N)).clamp(0.0, 1.0)
    torch.testing.assert_close(learner.rule.alpha, want, rtol=0, atol=1e-6)
    assert not torch.allclose(want, seen["alpha"])  # the step moved alpha


def test_metrics_cadence_and_comm_bytes() -> None:
    learner = make(algo="f-maddpg", update_every=4, updates_per_step=2, aggregate_every=2, warmup_steps=8)
    assert learner.maybe_update(4) is None  # warmup
    assert learner.maybe_update(9) is None  # not a multiple of update_every
    m1 = learner.maybe_update(12)
    assert m1 is not None and learner.counters["aggregations"] == 0
    m2 = learner.maybe_update(16)
    assert m2 is not None and learner.counters["aggregations"] == 1
    assert (m1["updates"].value.tolist(), m1["comm_bytes"].value.tolist()) == ([2], [0])
    assert m1["updates"].reduce == m1["comm_bytes"].reduce == "sum" and not m1["updates"].per_agent
    per_agent = 4 * (learner.actor_layout.per_net + learner.critic_layout.per_net)
    assert m2["comm_bytes"].value.tolist() == [2 * N * per_agent]
    assert m2["critic_loss"].value.shape == (1, N) and np.all(np.isfinite(m2["actor_loss"].value))
    assert m2["critic_loss"].reduce == "mean" and m2["critic_loss"].per_agent
    assert learner.counters["updates"] == 4
    empty = learner.empty_metrics()  # an episode without rounds: the same names
    assert set(empty) == set(m2) and np.isnan(empty["critic_loss"].value).all()
    assert empty["comm_bytes"].value.tolist() == [0]


def test_per_agent_gradient_clip_matches_clip_grad_norm() -> None:
    learner = make()
    # row norms ~0.02 (under grad_clip = 0.5: left alone), ~2.4 and ~73 (scaled down to 0.5)
    g = torch.randn(N, learner.actor_layout.row, generator=torch.Generator().manual_seed(0))
    g *= torch.tensor([[0.001], [0.1], [3.0]])
    small = g[0].clone()
    want = []
    for n in range(N):
        p = torch.nn.Parameter(torch.zeros(g.shape[1]))
        p.grad = g[n].clone()
        torch.nn.utils.clip_grad_norm_([p], 0.5)
        want.append(p.grad)
    learner._clip_per_agent(g)
    torch.testing.assert_close(g, torch.stack(want), rtol=1e-6, atol=1e-8)
    assert float(small.norm()) < 0.5 and torch.equal(g[0], small)  # an unclipped row is untouched
    torch.testing.assert_close(g[1:].norm(dim=1), torch.full((N - 1,), 0.5), rtol=1e-5, atol=0)


@pytest.mark.parametrize("encoding", ["raw", "ego"])
def test_act_shapes_noise_and_greedy_policy(encoding: str) -> None:
    learner = make(seeds=(0, 1), obs_encoding=encoding)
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
        np.testing.assert_allclose(pol(obs[r], 0), a0[r], rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="obs must have shape"):
        learner.act(obs[0])


@pytest.mark.parametrize("encoding", ["raw", "ego"])
def test_time_input_slot_feeds_t_over_T_to_the_actor_and_greedy_policy_reads_it(encoding: str) -> None:
    learner = make(seeds=(0, 1), obs_encoding=encoding, time_input="slot")
    train(learner, 3)
    obs = np.random.default_rng(0).uniform(-1, 1, (2, 5, N, S))
    with pytest.raises(ValueError, match="needs the episode slot"):
        learner.act(obs)
    a = {t: learner.act(obs, slot=t) for t in (0, 7, T - 1)}
    assert not np.array_equal(a[0], a[T - 1])  # the slot is an input
    sd = learner.state_dict()
    # by hand: actor n of run r on [encode(o_n), t / T]
    enc = hand_ego if encoding == "ego" else (lambda o: o)
    x = torch.cat([enc(torch.as_tensor(obs[1, :, 2], dtype=torch.float32)), torch.full((5, 1), 7 / T)], 1)
    want = torch.tanh(mlp(layer_params(sd, "actor.eval", 1, 2), x)).numpy()
    np.testing.assert_allclose(a[7][1, :, 2], want, rtol=1e-5, atol=1e-6)
    round_trip = st_load(st_save({k: v.contiguous() for k, v in sd.items()}))  # a checkpoint file
    for r in range(2):
        pol = greedy_policy(round_trip, run=r)
        for t, act in a.items():
            np.testing.assert_allclose(pol(obs[r], t), act[r], rtol=1e-6, atol=1e-6)
    assert StackedMaddpg.from_state_dict(round_trip).episode_slots == T
    with pytest.raises(ValueError, match="episode_slots"):
        StackedMaddpg(learner.config, OBS_INDEX, S)


def test_a_time_aware_learner_learns_an_action_that_depends_only_on_the_slot() -> None:
    # A one-slot problem (gamma 0, so Q = r): every agent is paid -(a_x - x*(t))^2 with x* = +0.8 in
    # the episode's first half and -0.8 in its second; the states carry no hint of t.
    learner = make(fill=0, time_input="slot", gamma=0.0, lr_actor=1e-3, actor_reg=0.0, batch_size=128)
    rng, B = np.random.default_rng(0), 4000
    t = rng.integers(0, T, (1, B))
    a = rng.uniform(-1, 1, (1, B, N, 2))
    want = np.where(t < T // 2, 0.8, -0.8)[..., None]  # [1, B, 1]
    learner.buffer.add(rng.uniform(-1, 1, (1, B, S)), a, -((a[..., 0] - want) ** 2), rng.uniform(-1, 1, (1, B, S)),
                       np.ones((1, B)), None, t)
    train(learner, 1000)
    obs = rng.uniform(-1, 1, (1, 64, N, S))
    early, late = learner.act(obs, slot=1)[..., 0], learner.act(obs, slot=T - 2)[..., 0]
    assert early.mean() > 0.4 and late.mean() < -0.4, (early.mean(), late.mean())  # untrained -0.33, -0.29; 0.63, -0.69


def test_observe_stores_each_transitions_own_slot_n_step_included() -> None:
    learner = make(fill=0, time_input="slot", n_step=3)
    rng = np.random.default_rng(0)
    for t in range(T):  # one episode of one env: slots 0 .. T - 1, flushed at the time limit
        learner.observe(rng.uniform(-1, 1, (1, 1, S)), rng.uniform(-1, 1, (1, 1, N, 2)), rng.normal(size=(1, 1, N)),
                        rng.uniform(-1, 1, (1, 1, S)), np.zeros((1, 1)), np.full((1, 1), t == T - 1), slot=t)
    slot, steps = learner.buffer.data["slot"][0, :T], learner.buffer.data["steps"][0, :T]
    assert slot.tolist() == list(range(T))  # a k-step transition keeps its first state's slot
    assert (slot + steps).tolist() == [min(t + 3, T) for t in range(T)]  # next states: t + k, at most T
    assert learner.buffer.state_dict()["buffer.slot"][0].tolist() == list(range(T))  # resume files hold it


def test_a_time_aware_learner_refuses_what_would_lose_its_slots(tmp_path) -> None:
    import json

    from pfdrl_cli import training

    learner = make(time_input="slot")
    one = [np.zeros((1, 1) + shape) for shape in ((S,), (N, 2), (N,), (S,), ())]
    with pytest.raises(ValueError, match="needs the episode slot of state"):
        learner.observe(*one)
    sd = learner.state_dict(include_buffer=True)
    for legacy_ok in (False, True):  # a file without buffer.slot: a time-aware learner cannot use it
        other = make(fill=0, time_input="none" if legacy_ok else "slot")
        old = {k: v for k, v in sd.items() if k != "buffer.slot"}
        if legacy_ok:
            other.buffer.load_state_dict(old)
            assert not other.buffer.data["slot"].any()
        else:
            with pytest.raises(KeyError, match="buffer.slot"):
                other.buffer.load_state_dict(old)
    # resumed by a learner of another episode length (a changed scenario): refused in one line
    other_T = StackedMaddpg(learner.config, OBS_INDEX, S, episode_slots=T + 1)
    with pytest.raises(DataError, match=f"episodes of {T} slots, this scenario's have {T + 1}"):
        training._check_resume_config(other_T, sd, tmp_path / "resume.safetensors")
    training._check_resume_config(StackedMaddpg(learner.config, OBS_INDEX, S, episode_slots=T), sd, tmp_path)
    for bad in ("1e400", "20.5", "true", "-1", "null"):  # a checkpoint's episode_slots is data
        meta = json.loads(sd["meta.config"].numpy().tobytes().decode())
        text = json.dumps(meta).replace(f'"episode_slots": {T}', f'"episode_slots": {bad}')
        hostile = {**sd, "meta.config": torch.frombuffer(bytearray(text.encode()), dtype=torch.uint8)}
        with pytest.raises(DataError, match="episode_slots"):
            greedy_policy(hostile)


def test_check_finite_names_the_first_bad_tensor() -> None:
    learner = make()
    train(learner, 1)
    assert learner.check_finite() is None
    with torch.no_grad():
        learner.critic_target[1, 3] = float("nan")
    assert learner.check_finite() == "critic.target"


def test_ego_encoding_by_hand_and_invariant_to_user_order() -> None:
    from pfdrl_cli.learn.encoding import encode

    # N = 3 UAVs, M = 4 users: own (0.5, 0.5), others (0, 0) and (1, -1)
    o = torch.tensor([[0.5, 0.5, 0.0, 0.0, 1.0, -1.0, 0.9, 0.9, 0.4, 0.5, -1.0, -1.0, 0.5, 0.2]])
    want = [0.5, 0.5, -0.5, -0.5, 0.5, -1.5,  # own, others - own
            -0.1, 0.0, 0.0, -0.3, 0.4, 0.4, -1.5, -1.5]  # users - own at distances 0.1, 0.3, 0.57, 2.1
    torch.testing.assert_close(encode(o, N, "ego"), torch.tensor([want]))
    assert encode(o, N, "raw") is o
    rng = np.random.default_rng(0)
    o = torch.as_tensor(rng.uniform(-1, 1, (50, 2 * N + 2 * M)), dtype=torch.float32)
    users = o[:, 2 * N :].view(50, M, 2)
    shuffled = torch.cat([o[:, : 2 * N], users[:, torch.as_tensor(rng.permutation(M))].reshape(50, -1)], 1)
    assert torch.equal(encode(o, N, "ego"), encode(shuffled, N, "ego"))  # users are a set
    torch.testing.assert_close(encode(o, N, "ego"), hand_ego(o))
    # exact ties (they occur at paper-45, ~1 row in 6,000) keep user index order, as a stable sort
    tie = torch.tensor([[0.0, 0.0, 0.5, 0.5, -0.5, 0.5, 0.0, 0.3, 0.3, 0.0, 0.0, -0.3, -0.3, 0.0]])
    got = encode(tie, N, "ego")[0, 2 * N :].view(M, 2)
    torch.testing.assert_close(got, tie[0, 2 * N :].view(M, 2))  # all four at distance 0.3: as given
    from pfdrl_cli.learn.encoding import _nearest_first

    d = torch.as_tensor(rng.integers(0, 4, (64, 45)), dtype=torch.float32)  # many ties
    assert torch.equal(_nearest_first(d), d.argsort(dim=-1, stable=True))


def test_checkpoints_without_an_encoding_field_load_as_raw() -> None:
    import json

    a = make(seeds=(0,))
    sd = a.state_dict()
    meta = json.loads(sd["meta.config"].numpy().tobytes().decode())
    del meta["config"]["obs_encoding"]  # a checkpoint from before the field existed
    sd["meta.config"] = torch.frombuffer(bytearray(json.dumps(meta).encode()), dtype=torch.uint8).clone()
    assert StackedMaddpg.from_state_dict(sd).config.obs_encoding == "raw"


@pytest.mark.parametrize("gpus", [0, 1])
def test_a_checkpoint_trained_on_a_gpu_opens_on_the_cpu_where_that_gpu_is_not(
        monkeypatch: pytest.MonkeyPatch, gpus: int) -> None:
    import json

    monkeypatch.setattr(torch.cuda, "is_available", lambda: gpus > 0)  # no GPU, or one: cuda:0 only
    monkeypatch.setattr(torch.cuda, "device_count", lambda: gpus)
    a = make(seeds=(0,))
    train(a, 2)
    sd = a.state_dict()
    meta = json.loads(sd["meta.config"].numpy().tobytes().decode())
    meta["config"]["device"] = "cuda:1"  # as a GPU run writes it
    sd["meta.config"] = torch.frombuffer(bytearray(json.dumps(meta).encode()), dtype=torch.uint8).clone()
    b = StackedMaddpg.from_state_dict(sd)
    assert b.device.type == "cpu" and b.config.device == "cpu"
    assert torch.equal(b.actor.flat, a.actor.flat) and torch.equal(b.critic.flat, a.critic.flat)
    assert StackedMaddpg.from_state_dict(sd, device="cpu").device.type == "cpu"  # an explicit device as before


def test_n_step_transitions_by_hand_with_truncation_and_termination() -> None:
    cfg = LearnerConfig.from_preset("smoke", n_step=3, gamma=0.5, hidden=(8,), shaping="none")
    learner = StackedMaddpg(cfg, OBS_INDEX, S, seeds=(0,))
    T = 5  # one 5-slot episode, 1 run, 2 envs; env 1 terminates at slot 1
    states = [np.full((1, 2, S), float(t)) for t in range(T + 1)]
    rewards = [np.full((1, 2, N), 10.0**t) for t in range(T)]  # 1, 10, 100, 1000, 10000
    for t in range(T):
        term = np.array([[False, t == 1]])
        learner.observe(states[t], np.full((1, 2, N, 2), t / 10), rewards[t], states[t + 1], term,
                        np.full((1, 2), t == T - 1))
    b = learner.buffer
    assert len(b) == 2 * T and not learner._window  # every slot stored once, nothing pending
    got = {(int(b.data["state"][0, i, 0]), e): i for i in range(2 * T) for e in (0, 1) if i % 2 == e}
    g = 0.5
    for t in range(T):
        k = min(3, T - t)  # the last two slots' windows are cut by the time limit
        i = got[(t, 0)]
        assert b.data["steps"][0, i] == k and b.data["terminated"][0, i] == 0
        assert b.data["next_state"][0, i, 0] == t + k  # bootstraps from s_{t+k}, also when truncated
        want = sum(g**j * 10.0 ** (t + j) for j in range(k))
        np.testing.assert_allclose(b.data["reward"][0, i].numpy(), want, rtol=1e-6)
        assert torch.all(b.data["action"][0, i] == torch.tensor(t / 10, dtype=torch.float32))
        i = got[(t, 1)]  # env 1: rewards after its termination at slot 1 do not count
        want1 = sum(g**j * 10.0 ** (t + j) for j in range(k) if t + j <= 1) if t <= 1 else want
        np.testing.assert_allclose(b.data["reward"][0, i].numpy(), want1, rtol=1e-6)
        assert b.data["terminated"][0, i] == (1.0 if t <= 1 else 0.0)


def test_n_step_target_discounts_by_the_stored_horizon() -> None:
    learner = make(n_step=3, fill=0)
    rng = np.random.default_rng(7)
    learner.buffer.add(rng.uniform(-1, 1, (1, 300, S)), rng.uniform(-1, 1, (1, 300, N, 2)),
                       rng.normal(size=(1, 300, N)), rng.uniform(-1, 1, (1, 300, S)),
                       rng.uniform(size=(1, 300)) < 0.1, rng.integers(1, 4, (1, 300)))
    batch, x = sample(learner)
    sd = learner.state_dict()
    g = learner.config.gamma
    idx = torch.as_tensor(OBS_INDEX)
    s2, term, steps = batch.next_state[0], batch.terminated[0], batch.steps[0]
    a2 = [torch.tanh(mlp(layer_params(sd, "actor.target", 0, j), s2[:, idx[j]])) for j in range(N)]
    for n in range(N):
        q2 = mlp(layer_params(sd, "critic.target", 0, n), torch.cat([s2, *a2], 1))[:, 0]
        want = batch.reward[0, :, n] + g**steps * (1 - term) * q2
        torch.testing.assert_close(x["y"][n], want, rtol=1e-5, atol=1e-6)
    assert len(set(steps.tolist())) == 3


def test_shared_init_gives_every_agent_of_a_run_the_same_networks() -> None:
    shared = make(seeds=(0, 1), fill=0)
    indep = make(seeds=(0, 1), fill=0, agent_init="independent")
    for flat in (shared.actor.flat, shared.critic.flat, shared.actor_target, shared.critic_target):
        rows = flat.view(2, N, -1)
        assert all(torch.equal(rows[r, n], rows[r, 0]) for r in range(2) for n in range(N))
        assert not torch.equal(rows[0, 0], rows[1, 0])  # runs still differ by seed
    torch.testing.assert_close(shared.fedavg(shared.actor.flat), shared.actor.flat)  # FedAvg of a common init: itself
    rows = indep.actor.flat.view(2, N, -1)
    assert not torch.equal(rows[0, 0], rows[0, 1])
    alone = make(seeds=(1,), fill=0)
    assert torch.equal(alone.actor.flat, shared.actor.flat.view(2, N, -1)[1])  # run 1's init alone or stacked


def test_correlated_noise_is_ar1_with_the_same_std_and_white_when_rho_is_zero() -> None:
    obs = np.zeros((1, 4000, N, 2 * N + 2 * M))
    white = make(fill=0)
    a = white.act(obs, 0.2, np.random.default_rng(5))
    b = make(fill=0, noise_corr=0.0).act(obs, 0.2, np.random.default_rng(5))
    assert np.array_equal(a, b)
    corr = make(fill=0, noise_corr=0.9)
    mean = corr.act(obs, 0.0)  # the deterministic action; noise = act - mean (away from the clip)
    draws = [corr.act(obs, 0.05, np.random.default_rng(k)) - mean for k in range(30)]
    n = np.stack(draws)  # [T, 1, E, N, 2]
    rho_hat = np.corrcoef(n[:-1].ravel(), n[1:].ravel())[0, 1]
    assert abs(rho_hat - 0.9) < 0.02 and abs(n.std() - 0.05) < 0.002 and abs(n[0].std() - 0.05) < 0.002
    corr.begin_episode(0)
    fresh = corr.act(obs, 0.05, np.random.default_rng(0)) - mean
    assert abs(np.corrcoef(fresh.ravel(), n[-1].ravel())[0, 1]) < 0.05  # restarted


def test_begin_episode_sets_the_scheduled_step_sizes_and_an_update_takes_them() -> None:
    """At episode 6 of a 4-episode decay to 0.5 both Adam step sizes are halved: an update round
    then equals one of a learner built with half the step sizes, bit for bit (halving is exact)."""
    sched = make(fill=300, lr_actor=1e-4, lr_critic=1e-3, lr_decay_episodes=4, lr_end_ratio=0.5)
    sched.begin_episode(1)
    assert [g["lr"] for g in sched.optimizer.param_groups] == pytest.approx([0.875e-4, 0.875e-3])
    sched.begin_episode(6)
    half = make(fill=300, lr_actor=0.5e-4, lr_critic=0.5e-3)
    full = make(fill=300, lr_actor=1e-4, lr_critic=1e-3)
    for learner in (sched, half, full):
        assert learner.maybe_update(8) is not None
    assert torch.equal(sched.actor.flat, half.actor.flat) and torch.equal(sched.critic.flat, half.critic.flat)
    assert not torch.equal(sched.actor.flat, full.actor.flat)


def test_ego_gradient_steps_with_stored_orders_equal_sorting_at_sample_time() -> None:
    """The buffer's store-time sort is only a saving: dropping the stored orders (the encoding
    sorts each sampled state again) gives the same parameters bit for bit."""
    from pfdrl_cli.sim import physics as ph

    N, M, R = 3, 6, 2
    S = 2 * N + 2 * M
    rng = np.random.default_rng(5)

    def learner() -> StackedMaddpg:
        cfg = LearnerConfig(batch_size=32, buffer_size=200, warmup_steps=0, update_every=1, updates_per_step=2)
        lr = StackedMaddpg(cfg, ph.observation_index(N, M), S, seeds=[7, 8])
        lr.buffer.add(states, rng_actions, rewards, next_states, np.zeros((R, 150)))
        return lr

    states = (rng.integers(-4, 5, (R, 150, S)) / 4.0).astype(np.float32)  # coarse: many ties
    next_states = (rng.integers(-4, 5, (R, 150, S)) / 4.0).astype(np.float32)
    rng_actions = rng.uniform(-1, 1, (R, 150, N, 2)).astype(np.float32)
    rewards = rng.normal(size=(R, 150, N)).astype(np.float32)
    stored, sorting = learner(), learner()
    assert stored.buffer.derived
    sorting.buffer.hooks, sorting.buffer.derived = {}, {}  # no stored orders: the encoding sorts
    for step in range(1, 4):
        stored.maybe_update(step)
        sorting.maybe_update(step)
    assert stored.counters["updates"] == 6
    for a, b in ((stored.actor.flat, sorting.actor.flat), (stored.critic.flat, sorting.critic.flat)):
        assert torch.equal(a, b)


def test_ego_refuses_an_observation_layout_the_stored_orders_would_misread() -> None:
    from pfdrl_cli.sim import physics as ph

    N, M = 3, 4
    idx = ph.observation_index(N, M)
    StackedMaddpg(LearnerConfig(), idx, 2 * N + 2 * M)  # the simulator's layout is fine
    users_reversed = idx.copy()
    users_reversed[:, 2 * N :] = idx[:, 2 * N :][:, ::-1]
    with pytest.raises(ValueError, match="observation_index's layout"):
        StackedMaddpg(LearnerConfig(), users_reversed, 2 * N + 2 * M)
    StackedMaddpg(LearnerConfig(obs_encoding="raw"), users_reversed, 2 * N + 2 * M)  # raw reads any layout


def test_fedprox_gradient_adds_mu_times_the_distance_to_the_last_global_model() -> None:
    # FedProx (Li et al. 2020): each local loss gets prox_mu / 2 ||w - w_global||^2, so the gradient
    # is the plain one plus prox_mu (w - w_global), w_global the model of the last aggregation
    mu = 0.5
    learner = make(seeds=(0, 1), algo="fedprox-maddpg", prox_mu=mu, updates_per_step=3)
    train(learner, 2)  # the last step of a round aggregates: the nets are at the anchor
    learner._gradient_step()  # a local step: the nets leave it
    rule = learner.rule
    assert not torch.equal(learner.actor.flat.detach(), rule.anchor_actor)
    _, x = sample(learner)
    learner._gradients(learner.actor, learner.critic, x)
    plain = learner.actor.grad.clone(), learner.critic.grad.clone()
    learner._gradients(learner.actor, learner.critic, x, rule.local_loss)
    for stack, anchor, g0 in ((learner.actor, rule.anchor_actor, plain[0]),
                              (learner.critic, rule.anchor_critic, plain[1])):
        P = stack.layout.per_net
        want = g0[:, :P] + mu * (stack.flat.detach()[:, :P] - anchor[:, :P])
        torch.testing.assert_close(stack.grad[:, :P], want, rtol=1e-5, atol=1e-7)
    sq = ((learner.actor.flat.detach() - rule.anchor_actor) ** 2).sum(1) + \
        ((learner.critic.flat.detach() - rule.anchor_critic) ** 2).sum(1)
    torch.testing.assert_close(rule.last_term, 0.5 * mu * sq, rtol=1e-5, atol=1e-8)


def test_fedprox_is_f_maddpg_at_algorithm_1s_cadence_and_with_mu_zero() -> None:
    # one gradient step per aggregation: every local step starts at the global model, where the
    # proximal term's gradient is exactly 0; prox_mu = 0 drops it at any cadence
    paper = {"updates_per_step": 1, "aggregate_every": 1}
    for kw in (paper, {"updates_per_step": 3, "prox_mu": 0.0}):
        f, prox = make(algo="f-maddpg", **kw), make(algo="fedprox-maddpg", **{"prox_mu": 1.0, **kw})
        train(f, 6)
        train(prox, 6)
        assert same(f, prox), kw
    f, prox = make(algo="f-maddpg", updates_per_step=3), make(algo="fedprox-maddpg", prox_mu=1.0, updates_per_step=3)
    train(f, 3)
    train(prox, 3)
    assert not same(f, prox)  # between aggregations the term pulls the local steps back
