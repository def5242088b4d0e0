"""StackedMaddpg: MADDPG, F-MADDPG, PF-MADDPG and APF-MADDPG for R runs x N agents at once.

Shapes (R runs trained as one batched learner, N agents, G = R * N stacked networks):
    act:      obs [R, E, N, obs_dim] -> action [R, E, N, 2]
    observe:  state [R, E, S], action [R, E, N, 2], reward [R, E, N], next_state [R, E, S],
              terminated [R, E]
    params:   theta (actors) [G, P_actor], mu (critics) [G, P_critic]; row g = r * N + n.
Federated aggregation never crosses runs: rows are reshaped to [R, N, P] and averaged over N.

One gradient step (`_gradient_step`) reads top to bottom: sample -> eq 9 targets -> eq 10
critic loss and eq 11 actor loss from the same pre-update parameters -> one backward pass,
written by hand with autograd's ops and bits (per pass of a few runs, `run_passes`) ->
per-agent clip -> Adam. The algorithm changes only `_targets_and_aggregation` (eqs 12-18).
Equations refer to the paper (docs/learners.md maps each to its line here).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import torch

from pfdrl_cli.errors import DataError
from pfdrl_cli.learn import nets
from pfdrl_cli.learn.buffer import Batch, ReplayBuffer, run_keys
from pfdrl_cli.learn.config import LEGACY_DEFAULTS, LearnerConfig
from pfdrl_cli.learn.encoding import ego_from_state, encode

Tensor = torch.Tensor


class StackedMaddpg:
    """R independent runs of one algorithm, each with N agents, trained as one learner."""

    def __init__(self, config: LearnerConfig, obs_index: np.ndarray, state_dim: int,
                 seeds: Sequence[int] = (0,)) -> None:
        self.config = cfg = config
        obs_index = np.asarray(obs_index)
        if obs_index.ndim != 2 or obs_index.min() < 0 or obs_index.max() >= state_dim:
            raise ValueError(f"obs_index must be [N, obs_dim] indices into a state of size {state_dim}")
        self.seeds = [int(s) for s in seeds]
        if not self.seeds:
            raise ValueError("at least one run seed is needed")
        self.R, (self.N, self.obs_dim) = len(self.seeds), obs_index.shape
        self.G, self.state_dim = self.R * self.N, int(state_dim)
        self.device = dev = torch.device(cfg.device)
        self.obs_index = torch.as_tensor(obs_index, dtype=torch.int64, device=dev)
        # ego: critic n sees the global state through UAV n's encoded view (o_n holds all of s)
        self.ego = cfg.obs_encoding == "ego"
        if self.ego and self.obs_dim != self.state_dim:
            raise ValueError("obs_encoding 'ego' needs o_n to be a permutation of the global state")
        own_first = np.stack([np.r_[2 * n, 2 * n + 1] for n in range(self.N)])
        if self.ego and not (np.array_equal(obs_index[:, :2], own_first)
                             and (obs_index[:, 2 * self.N :] == np.arange(2 * self.N, self.state_dim)).all()):
            # encode() reads P_n from the first two entries and the replay buffer's stored user
            # orders (user_order) read the users from the state's own block: o_n must keep both
            raise ValueError("obs_encoding 'ego' needs physics.observation_index's layout (own xy first, s's users)")
        # ego: critic n's action input is own-first too, in o_n's UAV order ([n] + the others in
        # index order), so row j of every critic's action weights means the same thing for every
        # agent and a parameter average (eqs 14-15) mixes like with like.
        self.uav_order = torch.as_tensor([[n] + [j for j in range(self.N) if j != n] for n in range(self.N)],
                                         dtype=torch.int64, device=dev)  # [N, N]
        self.actor_layout = nets.Layout((self.obs_dim, *cfg.hidden, 2), self.G)
        self.critic_layout = nets.Layout((self.state_dim + 2 * self.N, *cfg.hidden, 1), self.G)
        # Each run draws its actors then its critics from a generator seeded by its seed only,
        # so run r's init is the same alone or stacked.
        gens = [torch.Generator().manual_seed(seed) for seed in self.seeds]
        shared = cfg.agent_init == "shared"
        theta = nets.init_flat(self.actor_layout, self.R, gens, shared).to(dev)
        mu = nets.init_flat(self.critic_layout, self.R, gens, shared).to(dev)
        self.theta = nets.Stack(self.actor_layout, theta)  # actor evaluation nets theta_n
        self.mu = nets.Stack(self.critic_layout, mu, split_first=self.state_dim)  # critic evaluation nets mu_n
        self.set_runs_per_pass()
        self.theta_target = theta.clone()  # theta'_n
        self.mu_target = mu.clone()  # mu'_n
        # fused Adam: measured fastest on 2 CPU threads (116 us vs 316 us foreach, 327 us for-loop)
        self.optimizer = torch.optim.Adam(
            [{"params": [theta], "lr": cfg.lr_actor}, {"params": [mu], "lr": cfg.lr_critic}], fused=True)
        a0 = cfg.alpha_init if cfg.algo == "apf-maddpg" else cfg.alpha
        self.alpha = torch.full((self.R, self.N), a0, dtype=torch.float32, device=dev)
        # ego: the buffer sorts each state's users once when it stores it (not at every sampling)
        self.buffer = ReplayBuffer(self.R, cfg.buffer_size, self.state_dim, self.N, dev, sort_users=self.ego)
        self._window: list[tuple[np.ndarray, ...]] = []  # n-step: the last < n_step slots not yet stored
        self._noise: np.ndarray | None = None  # AR(1) exploration noise state [R, E, N, 2]
        self.keys = run_keys(torch.tensor(self.seeds, dtype=torch.int64)).to(dev)
        self.counters = {"updates": 0, "rounds": 0, "aggregations": 0, "samples": 0, "comm_bytes": 0}
        eye = torch.eye(self.N, dtype=torch.bool, device=dev)
        self._own = eye.view(1, self.N, 1, self.N, 1)  # [1, n, 1, j, 1]: j == n

    def set_runs_per_pass(self, runs_per_pass: int | None = None) -> None:
        """Split each gradient step's work into passes of about `runs_per_pass` runs (None: the
        default for the device, see `run_passes`). Only the speed changes: run r's numbers are
        the same whichever pass computes them (each run's rows are computed alone or stacked
        bit for bit: tests/test_learn_math.py::test_stacked_runs_equal_each_run_alone), and
        Adam, clipping and the target updates still treat all R runs in one op each."""
        self.passes = run_passes(self.R, self.device, runs_per_pass)
        self._pass_rows = [slice(r0 * self.N, r1 * self.N) for r0, r1 in self.passes]  # their networks' rows
        self._pass_stacks = [(self.theta.rows(g.start, g.stop), self.mu.rows(g.start, g.stop))
                             for g in self._pass_rows]

    # ---------------------------------------------------------------- acting and storing
    def act(self, obs: np.ndarray, noise_std: float = 0.0,
            generator: np.random.Generator | Sequence[np.random.Generator] | None = None,
            *, uniform: bool = False) -> np.ndarray:
        """Actions [R, E, N, 2] float32 in [-1, 1] for obs [R, E, N, obs_dim].

        pi_n(o_n) plus N(0, noise_std^2) noise drawn from `generator` (one Generator for all
        runs, or a sequence of R, one per run), clipped to [-1, 1]; deterministic when
        noise_std == 0. `uniform=True` returns U(-1, 1) actions instead (warmup). With
        `noise_corr` = rho > 0 the noise is AR(1) over calls, n_t = rho n_(t-1) + sqrt(1 - rho^2)
        eps_t (marginal std noise_std, correlation time 1 / (1 - rho) slots), restarted by
        `begin_episode`.
        """
        R, N = self.R, self.N
        obs = np.asarray(obs)
        if obs.ndim != 4 or obs.shape[0] != R or obs.shape[2:] != (N, self.obs_dim):
            raise ValueError(f"obs must have shape [R={R}, E, N={N}, obs_dim={self.obs_dim}], got {list(obs.shape)}")
        E = obs.shape[1]
        if uniform or noise_std > 0:
            if generator is None:
                raise ValueError("a generator is needed for exploration noise or uniform actions")
            draw = (lambda g, shape: g.uniform(-1.0, 1.0, shape)) if uniform else \
                (lambda g, shape: g.normal(0.0, noise_std, shape))
            if isinstance(generator, np.random.Generator):
                extra = draw(generator, (R, E, N, 2))
            else:
                extra = np.stack([draw(g, (E, N, 2)) for g in generator])
            if uniform:
                return extra.astype(np.float32)
            rho = self.config.noise_corr
            if rho > 0:
                if self._noise is None or self._noise.shape != extra.shape:
                    self._noise = extra  # start in the stationary distribution (std noise_std)
                else:
                    self._noise = rho * self._noise + np.sqrt(1.0 - rho * rho) * extra
                extra = self._noise
        o = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        with torch.no_grad():
            x = encode(o.transpose(1, 2).reshape(self.G, E, self.obs_dim), N, self.config.obs_encoding)
            a = torch.tanh(nets.forward(nets.views(self.theta.flat, self.actor_layout), x))
            act = a.view(R, N, E, 2).transpose(1, 2).cpu().numpy()
        if noise_std > 0:
            act = act + extra
        return np.clip(act, -1.0, 1.0).astype(np.float32)

    def begin_episode(self) -> None:
        """Restart the AR(1) exploration noise (a new episode starts from a fresh draw)."""
        if self._window:
            raise ValueError("n-step transitions are still pending: pass truncated= on an episode's last slot")
        self._noise = None

    def warming_up(self, env_steps: int) -> bool:
        """True while actions should be uniform random (before `warmup_steps` env steps)."""
        return env_steps < self.config.warmup_steps

    def observe(self, state: np.ndarray, action: np.ndarray, reward: np.ndarray,
                next_state: np.ndarray, terminated: np.ndarray, truncated: np.ndarray | None = None,
                hover: np.ndarray | None = None, next_hover: np.ndarray | None = None) -> None:
        """Store E transitions per run (shapes in the module doc); `terminated` is 0 on time limits.

        shaping = "hover" (potential-based, Ng, Harada & Russell 1999) stores r + gamma Phi(s') -
        Phi(s) with Phi(s) = hover_reward(s) / (1 - gamma) (0 after a termination): `hover` and
        `next_hover` [R, E, N] are eq 7's reward of a slot spent hovering at s and at s'
        (`UavMecEnv.hover_reward`). Phi is the value of hovering at s forever with the users
        standing still, so the critics learn values relative to hovering and a move's gain
        appears in its own reward rather than only in bootstrapped values ~50x its size; the
        optimal policy of the discounted problem does not change (docs/learners.md).

        With n_step = k > 1, a transition is stored once its k-slot return is known: (s_t, a_t,
        sum_{i<k} gamma^i r_{t+i}, s_{t+k}, steps = k), rewards after a termination excluded.
        `truncated` [R, E] marks the last slot of an episode (the time limit): the window is
        flushed with shorter returns that bootstrap from the final state (truncation is not
        termination). The E envs of a batch must end their episodes together; between episodes
        nothing is pending, so checkpoints taken there hold the learner's whole state.
        """
        if self.config.shaping == "hover":
            if hover is None or next_hover is None:
                raise ValueError("shaping 'hover' needs hover and next_hover (UavMecEnv.hover_reward)")
            gamma = self.config.gamma
            alive = 1.0 - np.asarray(terminated, dtype=np.float64)[..., None]
            phi, next_phi = np.asarray(hover) / (1.0 - gamma), np.asarray(next_hover) / (1.0 - gamma)
            reward = np.asarray(reward, dtype=np.float64) + gamma * (alive * next_phi) - phi
        if self.config.n_step == 1:
            self.buffer.add(state, action, reward, next_state, terminated)
            return
        ends = np.asarray(truncated if truncated is not None else False)
        if ends.any() and not ends.all():
            raise ValueError("n-step returns need the envs of a batch to end their episodes together")
        self._window.append(tuple(np.array(v, dtype=np.float32) for v in (state, action, reward, terminated)))
        next_state = np.asarray(next_state, dtype=np.float32)
        if len(self._window) == self.config.n_step:
            self._store_oldest(next_state)
        while ends.any() and self._window:
            self._store_oldest(next_state)

    def _store_oldest(self, next_state: np.ndarray) -> None:
        """Store the window's oldest transition with its len(window)-step return."""
        gamma = self.config.gamma
        state0, action0 = self._window[0][:2]
        ret = np.zeros_like(self._window[0][2])  # [R, E, N]
        alive = np.ones_like(self._window[0][3])  # [R, E]: no termination yet
        for i, (_, _, reward, terminated) in enumerate(self._window):
            ret += (gamma ** i) * alive[..., None] * reward
            alive = alive * (1.0 - terminated)
        steps = np.full(alive.shape, len(self._window), dtype=np.float32)
        self.buffer.add(state0, action0, ret, next_state, 1.0 - alive, steps)
        self._window.pop(0)

    def rho(self) -> Tensor:
        """Aggregation weights rho_n [R, N] (eqs 14-15), summing to 1 per run.

        "buffer" weights agents by their stored samples; the shared buffer gives every agent
        the same count, so in this setting it equals "uniform".
        """
        counts = torch.full((self.R, self.N), float(max(len(self.buffer), 1)), device=self.device)
        if self.config.rho == "uniform":
            counts = torch.ones_like(counts)
        return counts / counts.sum(1, keepdim=True)

    # ---------------------------------------------------------------- one gradient step
    # The helpers below take tensors of any number R' of runs (leading axis; a pass's runs) and
    # return rows r' * N + n for its R' * N networks.
    def _expand(self, t: Tensor) -> Tensor:
        """[R', ...] -> [R' * N, ...]: the same tensor for each of a run's N agents."""
        R, N = t.shape[0], self.N
        return t.unsqueeze(1).expand(R, N, *t.shape[1:]).reshape(R * N, *t.shape[1:])

    def _joint(self, action: Tensor) -> Tensor:
        """Critic action input [R' * N, B, 2N] from the joint action [R', B, N, 2].

        raw: (a_1..a_N) for every agent n, as eq 8 writes it; ego: (a_n, then a_j for j != n in
        index order), the order of o_n's UAV block.
        """
        R, B, N = action.shape[0], action.shape[1], self.N
        if not self.ego:
            return self._expand(action.reshape(R, B, 2 * N))
        own_first = action.index_select(2, self.uav_order.reshape(-1)).view(R, B, N, 2 * N)  # [r, b, n, (j, xy)]
        return own_first.transpose(1, 2).reshape(R * N, B, 2 * N)

    def _per_agent(self, t: Tensor) -> Tensor:
        """[R', B, N, ...] -> [R' * N, B, ...]."""
        return t.transpose(1, 2).reshape(t.shape[0] * self.N, t.shape[1], *t.shape[3:])

    def _obs(self, state: Tensor, order: Tensor | None = None) -> Tensor:
        """Actor input encode(o_n), o_n = s[obs_index[n]]: [R', B, S] -> [R' * N, B, obs_dim].

        Gathering rows of s^T [R, S, B] copies whole rows; gathering columns of s is ~4x slower.
        With `raw` the result is a transposed view (fine for bmm). `order` [R, N, B, M] is the
        buffer's stored `user_order(state)` (ego): the sort is spared, and `ego_from_state`
        encodes straight from s (o_n is never gathered).
        """
        if order is not None:
            return ego_from_state(state, order, self.uav_order)
        R, B = state.shape[:2]
        rows = state.transpose(1, 2).contiguous().index_select(1, self.obs_index.reshape(-1))
        return encode(rows.view(R * self.N, self.obs_dim, B).transpose(1, 2), self.N, self.config.obs_encoding)

    def _split(self, mu: nets.Layers | nets.Stack) -> tuple[nets.Layers, Tensor, Tensor]:
        """(layers, w_0[:S], w_0[S:]) of critic parameters given as layers or a Stack."""
        if isinstance(mu, nets.Stack) and mu.split is not None:
            return mu.layers, mu.split[0], mu.split[1]
        layers = mu.layers if isinstance(mu, nets.Stack) else mu
        return layers, layers[0][0][:, : self.state_dim], layers[0][0][:, self.state_dim :]

    def _critic_pre(self, mu: nets.Layers | nets.Stack, state_g: Tensor, joint_action: Tensor) -> Tensor:
        """First-layer pre-activation of Q_n(s, a_1..a_N): b_0 + s @ w_0[:S] + a @ w_0[S:].

        The action term is added in place (baddbmm's backward keeps its inputs, not its addend):
        the same sums as out of place, without copying [G', B, H] once more (G' = R' * N, the
        networks of the runs at hand)."""
        layers, w0s, w0a = self._split(mu)
        return nets.affine(state_g, w0s, layers[0][1], "after").baddbmm_(joint_action, w0a)

    def _critic_tail(self, mu: nets.Layers, pre: Tensor) -> Tensor:
        """Q [G', B] from the first-layer pre-activation (minibatch rows: `bias` "after", nets.affine)."""
        return nets.forward(mu[1:], torch.relu(pre), bias="after").squeeze(-1)

    def _prepare(self, batch: Batch, rows: slice = slice(None)) -> dict[str, Tensor]:
        """Per-agent views of a sampled batch of R' runs and the eq 9 targets y [R' * N, B];
        `rows` are those runs' rows of the stacked networks (the default: all R runs)."""
        (R, B), N, cfg = batch.state.shape[:2], self.N, self.config
        with torch.no_grad():
            obs_next = self._obs(batch.next_state, batch.next_order)
            a_next = torch.tanh(nets.forward(nets.views(self.theta_target[rows], self.actor_layout),
                                             obs_next, bias="after"))  # a'_j = pi'_j(o'_j)
            joint_next = self._joint(a_next.view(R, N, B, 2).transpose(1, 2))
            mu_t = nets.views(self.mu_target[rows], self.critic_layout)
            state_next = obs_next if self.ego else self._expand(batch.next_state)
            q_next = self._critic_tail(mu_t, self._critic_pre(mu_t, state_next, joint_next))
            reward = batch.reward.transpose(1, 2).reshape(R * N, B)
            not_done = 1.0 - self._expand(batch.terminated)
            if cfg.n_step == 1:
                y = reward + cfg.gamma * not_done * q_next  # eq 9 (bootstraps through time limits)
            else:  # k-step target: the stored reward is already sum_{i<k} gamma^i r_{t+i}
                y = reward + torch.pow(cfg.gamma, self._expand(batch.steps)) * not_done * q_next
        obs = self._obs(batch.state, batch.order)
        return {"obs": obs, "state": obs if self.ego else self._expand(batch.state),
                "joint_action": self._joint(batch.action),
                "own_action": self._per_agent(batch.action), "y": y}

    def _forward(self, theta: nets.Layers, mu: nets.Stack, x: dict[str, Tensor]
                 ) -> tuple[Tensor, Tensor, dict[str, Any]]:
        """Critic loss (eq 10) and actor loss (eq 11) per agent [G'] from the same parameters
        (the G' = R' * N networks of `theta` and `mu`, the rows `x` was prepared for), and the
        activations their gradients need (`_backward`)."""
        N = self.N
        layers, _, w0a = self._split(mu)
        pre = self._critic_pre(mu, x["state"], x["joint_action"])  # Q_n(s, a_1..a_N), buffer actions
        q, critic_in = nets.forward_keep(layers[1:], torch.relu(pre))
        d = x["y"] - q.squeeze(-1)
        critic_loss = d.pow(2).mean(1)  # eq 10
        # eq 11: Q_n(s, a_1..a_N) with a_n = pi_n(o_n) and a_j (j != n) from the buffer
        # (openai/maddpg). Swapping a_n in the joint action only changes the first layer by
        # (pi_n - a_n) @ w_0[rows of a_n], so that is all that is recomputed; the critic is
        # detached (the actor loss never moves mu), and row n uses critic n only.
        h, actor_in = nets.forward_keep(theta, x["obs"])  # h [G', B, 2]: pre-tanh actor output
        pi = torch.tanh(h)
        if self.ego:  # own-first joint action: a_n is rows 0-1 for every agent
            w_own = w0a.detach()[:, :2]
        else:
            w_rnj = w0a.detach().reshape(-1, N, N, 2, w0a.shape[-1])  # [r, n, j, 2, H]
            w_own = w_rnj.diagonal(dim1=1, dim2=2).permute(0, 3, 1, 2).reshape(w0a.shape[0], 2, -1)  # j == n
        # in place on pre's memory (relu(pre) above has its own result, and nothing saved pre):
        # the same sums as a new tensor, one [G', B, H] copy fewer
        pre_pi = pre.detach().baddbmm_(pi - x["own_action"], w_own)
        frozen = [(w.detach(), b.detach()) for w, b in layers[1:]]
        q_pi, pi_in = nets.forward_keep(frozen, torch.relu_(pre_pi))
        actor_loss = -q_pi.squeeze(-1).mean(1)
        if self.config.actor_reg > 0:  # keeps tanh out of saturation, as openai/maddpg's p_reg does
            actor_loss = actor_loss + self.config.actor_reg * h.pow(2).mean((1, 2))
        saved = {"d": d, "critic_in": critic_in, "actor_in": actor_in, "h": h, "pi": pi, "w_own": w_own,
                 "frozen": frozen, "pi_in": pi_in}
        return critic_loss, actor_loss, saved

    def _losses(self, theta: nets.Layers, mu: nets.Stack, x: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """The losses of `_forward` alone, differentiable by autograd: the reference for `_backward`."""
        critic_loss, actor_loss, _ = self._forward(theta, mu, x)
        return critic_loss, actor_loss

    def _clip_per_agent(self, grad: Tensor) -> None:
        """clip_grad_norm_ semantics, but the norm is over each agent's own row."""
        coef = (self.config.grad_clip / (grad.norm(dim=1) + 1e-6)).clamp_(max=1.0)
        grad.mul_(coef[:, None])

    @torch.no_grad()
    def _backward(self, theta: nets.Stack, mu: nets.Stack, x: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """Losses [G'] of one pass, their gradients written into the pass's rows of theta and mu.

        Agent n's losses depend only on row n of theta and mu, so the gradient of the sum of all
        losses gives every agent the gradient of its own (eqs 10-11). It is taken by hand, with
        the ops autograd's backward of `_losses` runs, in its order where the order changes a
        rounding, so on this CPU build the gradients are autograd's bit for bit
        (tests/test_learn_math.py::test_manual_gradients_equal_autograd). What it saves: the
        autograd graph, a [G', B, H] product in the actor loss's path, a K = 1 product at the
        critic's Q layer, and a write to new memory per ReLU backward (docs/learners.md).
        """
        critic_loss, actor_loss, s = self._forward(theta.layers, mu, x)
        B = s["d"].shape[1]
        inv_b = torch.ones((), dtype=s["d"].dtype, device=self.device).div_(B)  # MeanBackward's 1 / B
        # critic: d/dq of mean_b (y - q)^2 = -(1 / B) * (2 (y - q)) (Mean-, Pow-, SubBackward),
        # contiguous as autograd's: y's strides (a transposed reward) would change the bias sum's order
        g_q = (inv_b * (2.0 * s["d"])).neg_().contiguous().unsqueeze(-1)
        views = mu.grad_views  # [w_0 state rows, w_0 action rows, b_0, w_1, b_1, ...]
        g = nets.backward_keep(mu.layers[1:], s["critic_in"], g_q, views[3:])
        g_pre = nets.relu_backward_(g, s["critic_in"][0])
        nets.weight_grad(x["state"], g_pre, views[0])
        nets.weight_grad(x["joint_action"], g_pre, views[1])
        torch.sum(g_pre, 1, keepdim=True, out=views[2])
        # actor: d/dq_pi of -mean_b q_pi = -(1 / B) in every row, so the gradient at the critic's
        # last hidden layer is the row -(1 / B) w_last^T broadcast over the batch (autograd's
        # [G', B, 1] @ [G', 1, H] product has one multiplication per element: the same bits,
        # without writing [G', B, H]); then through the rest of the frozen critic to pi, and tanh
        frozen, pi_in = s["frozen"], s["pi_in"]
        g = (-inv_b * frozen[-1][0].transpose(1, 2)).expand_as(pi_in[-1])  # dL/d(last hidden output)
        g = torch.ops.aten.threshold_backward(g, pi_in[-1], 0)  # out of place: g is a broadcast view
        if len(frozen) > 1:
            g = nets.relu_backward_(nets.backward_keep(frozen[:-1], pi_in[:-1], g), pi_in[0])
        g_h = torch.ops.aten.tanh_backward(g.bmm(s["w_own"].transpose(1, 2)), s["pi"])
        if self.config.actor_reg > 0:  # d/dh of reg * mean(h^2) = (reg / 2B) * 2h (Mul-, Mean-, PowBackward)
            reg = torch.full((), self.config.actor_reg, dtype=s["h"].dtype, device=self.device).div_(2 * B)
            g_h = g_h + reg * (2.0 * s["h"])
        nets.backward_keep(theta.layers, s["actor_in"], g_h, theta.grad_views, input_grad=False)
        return critic_loss, actor_loss

    def _gradient_step(self) -> tuple[Tensor, Tensor, list[dict[str, Tensor]]]:
        """One gradient step of all runs; returns the losses [G] and each pass's prepared batch."""
        cfg = self.config
        idx = self.buffer.sample_indices(self.keys, self.counters["samples"], cfg.batch_size)
        self.counters["samples"] += 1
        critic, actor, xs = [], [], []
        for (r0, r1), rows, (theta, mu) in zip(self.passes, self._pass_rows, self._pass_stacks, strict=True):
            x = self._prepare(self.buffer.sample(idx[r0:r1], first_run=r0), rows)
            critic_loss, actor_loss = self._backward(theta, mu, x)
            critic.append(critic_loss)
            actor.append(actor_loss)
            xs.append(x)
        if cfg.grad_clip > 0:
            self._clip_per_agent(self.theta.grad)
            self._clip_per_agent(self.mu.grad)
        self.optimizer.step()
        self.counters["updates"] += 1
        return torch.cat(critic), torch.cat(actor), xs

    # ---------------------------------------------------------------- eqs 12-18
    def fedavg(self, p: Tensor) -> Tensor:
        """theta_global = sum_n rho_n theta_n within each run (eqs 14-15), repeated to [G, P]."""
        R, N = self.R, self.N
        g = (p.view(R, N, -1) * self.rho().unsqueeze(-1)).sum(1, keepdim=True)
        return g.expand(R, N, p.shape[1]).reshape(self.G, p.shape[1])

    def _mix(self, local: Tensor, global_: Tensor) -> Tensor:
        """theta*_n = alpha_n theta_n + (1 - alpha_n) theta_global (eqs 17-18)."""
        alpha = self.alpha.reshape(self.G, 1)
        return alpha * local + (1 - alpha) * global_

    @torch.no_grad()
    def _targets_and_aggregation(self, aggregate: bool, xs: list[dict[str, Tensor]]) -> None:
        """Eqs 12-18 after a gradient step. `xs` are the prepared batches of that step's passes,
        one per entry of `self.passes` in order (`_gradient_step` returns them; APF-MADDPG's
        alpha step recomputes the losses on them)."""
        cfg = self.config
        theta, mu = self.theta.flat, self.mu.flat
        src_theta, src_mu = theta, mu
        if aggregate and cfg.federated:
            g_theta, g_mu = self.fedavg(theta), self.fedavg(mu)  # eqs 14-15
            if cfg.algo == "f-maddpg":
                theta.copy_(g_theta)  # distributed back: eval nets <- global
                mu.copy_(g_mu)
            else:
                star_theta = self._mix(theta, g_theta)  # eq 17
                star_mu = self._mix(mu, g_mu)  # eq 18
                if cfg.algo == "apf-maddpg":
                    self._adapt_alpha(star_theta, star_mu, g_theta, g_mu, xs)
                if cfg.personalize == "eval":  # second reading of eq 16: theta*_n replaces theta_n
                    theta.copy_(star_theta)
                    mu.copy_(star_mu)
                else:  # Algorithm 1: theta*_n feeds the target update, eval nets stay local
                    src_theta, src_mu = star_theta, star_mu
            self.counters["aggregations"] += 1
            self.counters["comm_bytes"] += 2 * self.N * self.comm_bytes_per_agent
        tau = cfg.tau
        self.theta_target.mul_(1 - tau).add_(src_theta, alpha=tau)  # eq 12
        self.mu_target.mul_(1 - tau).add_(src_mu, alpha=tau)  # eq 13

    def _adapt_alpha(self, star_theta: Tensor, star_mu: Tensor, g_theta: Tensor, g_mu: Tensor,
                     xs: list[dict[str, Tensor]]) -> None:
        """APFL step: alpha_n <- clip(alpha_n - eta * dL/dalpha_n, 0, 1).

        dL/dalpha_n = <theta_n - theta_global, grad L(theta*_n)> for L = the actor loss at
        theta*_n and the critic loss at mu*_n, on this round's last batch. Each inner product
        is taken as a cosine (divided by both norms) so the two losses count equally whatever
        their scales, and eta is a step in alpha units.
        """
        ts = nets.Stack(self.actor_layout, star_theta.clone())
        ms = nets.Stack(self.critic_layout, star_mu.clone(), split_first=self.state_dim)
        for g, x in zip(self._pass_rows, xs, strict=True):
            self._backward(ts.rows(g.start, g.stop), ms.rows(g.start, g.stop), x)

        def cosine(d: Tensor, g: Tensor) -> Tensor:
            return (d * g).sum(1) / (d.norm(dim=1) * g.norm(dim=1) + 1e-12)

        d_alpha = 0.5 * (cosine(self.theta.flat - g_theta, ts.grad) + cosine(self.mu.flat - g_mu, ms.grad))
        self.alpha.sub_(self.config.apf_lr * d_alpha.view(self.R, self.N)).clamp_(0.0, 1.0)

    @property
    def comm_bytes_per_agent(self) -> int:
        """float32 bytes one agent uploads (and, again, downloads) per aggregation."""
        return 4 * (self.actor_layout.per_net + self.critic_layout.per_net)

    # ---------------------------------------------------------------- the cadence
    def maybe_update(self, env_steps: int) -> dict[str, Any] | None:
        """Run an update round if `env_steps` (vectorised env steps so far) calls for one.

        A round is `updates_per_step` gradient steps, each followed by the soft target update;
        every `aggregate_every`-th round, the last one aggregates first (Algorithm 1). Returns
        None when no round ran, else the round's metrics: critic_loss / actor_loss [R, N]
        (means over the round), alpha [R, N], comm_bytes (bytes up + down of all agents, per
        run, in this round), updates, aggregated.
        """
        cfg = self.config
        if (env_steps < cfg.warmup_steps or env_steps % cfg.update_every != 0
                or len(self.buffer) < cfg.batch_size):
            return None
        aggregate = cfg.federated and (self.counters["rounds"] + 1) % cfg.aggregate_every == 0
        comm_before = self.counters["comm_bytes"]
        critic_sum = torch.zeros(self.G, device=self.device)
        actor_sum = torch.zeros(self.G, device=self.device)
        for i in range(cfg.updates_per_step):
            critic_loss, actor_loss, xs = self._gradient_step()
            critic_sum += critic_loss
            actor_sum += actor_loss
            self._targets_and_aggregation(aggregate and i == cfg.updates_per_step - 1, xs)
        self.counters["rounds"] += 1
        k = cfg.updates_per_step
        return {
            "critic_loss": (critic_sum / k).view(self.R, self.N).cpu().numpy(),
            "actor_loss": (actor_sum / k).view(self.R, self.N).cpu().numpy(),
            "alpha": self.alpha.cpu().numpy().copy(),
            "comm_bytes": self.counters["comm_bytes"] - comm_before,
            "updates": k,
            "aggregated": aggregate,
        }

    # ---------------------------------------------------------------- checkpoints
    def _families(self) -> dict[str, tuple[Tensor, nets.Layout]]:
        return {"actor.eval": (self.theta.flat, self.actor_layout),
                "actor.target": (self.theta_target, self.actor_layout),
                "critic.eval": (self.mu.flat, self.critic_layout),
                "critic.target": (self.mu_target, self.critic_layout)}

    def state_dict(self, include_buffer: bool = False) -> dict[str, Tensor]:
        """Flat name -> contiguous CPU tensor, ready for safetensors.

        Per-layer weights `actor.eval.w0` [R, N, in, out] and biases `actor.eval.b0` [R, N, out]
        (likewise actor.target, critic.eval, critic.target); Adam moments `adam.actor.exp_avg`
        [R, N, P] (each row in the layer order of nets.Layout) and `adam.actor.step`; alpha [R, N];
        `counter.*`; `rng.keys` (the buffer sampler's state with counter.samples); and `meta.*`
        (config JSON as uint8, obs_index, seeds) so that `from_state_dict` can rebuild the
        learner alone. The replay buffer is included only when asked (~85 MB per run at
        paper-45, copied; training's checkpoint takes views of it instead, to save memory).
        """
        R, N = self.R, self.N
        out: dict[str, Tensor] = {}
        for name, (flat, layout) in self._families().items():
            for i, (w, b) in enumerate(nets.views(flat.detach(), layout)):
                out[f"{name}.w{i}"] = w.reshape(R, N, *w.shape[1:]).cpu().clone()
                out[f"{name}.b{i}"] = b.reshape(R, N, -1).cpu().clone()
        for name, p in (("actor", self.theta.flat), ("critic", self.mu.flat)):
            for k, v in self.optimizer.state.get(p, {}).items():
                out[f"adam.{name}.{k}"] = (v.view(R, N, -1) if v.dim() == 2 else v).cpu().clone()
        out["alpha"] = self.alpha.cpu().clone()
        out["rng.keys"] = self.keys.cpu().clone()
        for k, v in self.counters.items():
            out[f"counter.{k}"] = torch.tensor(v, dtype=torch.int64)
        meta = json.dumps({"config": self.config.to_dict(), "state_dim": self.state_dim}).encode()
        out["meta.config"] = torch.frombuffer(bytearray(meta), dtype=torch.uint8).clone()
        out["meta.obs_index"] = self.obs_index.cpu().clone()
        out["meta.seeds"] = torch.tensor(self.seeds, dtype=torch.int64)
        if include_buffer:
            out.update({k: v.cpu().clone() for k, v in self.buffer.state_dict().items()})
        return out

    def load_state_dict(self, sd: Mapping[str, Tensor]) -> None:
        """Restore what `state_dict` wrote (bit-exact); shapes must match this learner."""
        try:
            with torch.no_grad():
                for name, (flat, layout) in self._families().items():
                    for i, (w, b) in enumerate(nets.views(flat, layout)):
                        w.copy_(sd[f"{name}.w{i}"].reshape(w.shape))
                        b.copy_(sd[f"{name}.b{i}"].reshape(b.shape))
                for name, p in (("actor", self.theta.flat), ("critic", self.mu.flat)):
                    prefix = f"adam.{name}."
                    st = {k[len(prefix):]: v.to(self.device).clone() for k, v in sd.items() if k.startswith(prefix)}
                    if st:
                        for k in ("exp_avg", "exp_avg_sq"):
                            st[k] = st[k].reshape(p.shape)
                        self.optimizer.state[p] = st
                    else:
                        self.optimizer.state.pop(p, None)
                self.alpha.copy_(sd["alpha"])
                self.keys.copy_(sd["rng.keys"])
            for k in self.counters:
                self.counters[k] = int(sd[f"counter.{k}"])
            if "buffer.size" in sd:
                self.buffer.load_state_dict(dict(sd))
        except (KeyError, RuntimeError) as e:
            raise DataError(f"checkpoint does not match this learner: {e}") from e

    @classmethod
    def from_state_dict(cls, sd: Mapping[str, Tensor], device: str | None = None) -> StackedMaddpg:
        """Rebuild a learner (config, sizes, seeds) from a state dict alone and load it.

        `device` None: the device it was trained on, or the CPU where that is a GPU this machine lacks
        (a checkpoint from a GPU machine opens on a laptop, or on a machine with fewer GPUs)."""
        try:
            meta = json.loads(sd["meta.config"].cpu().numpy().tobytes().decode())
            cfg_d = checkpoint_config(sd)
            if device is None and not _available(str(cfg_d.get("device", "cpu"))):
                device = "cpu"
            cfg_d = {**cfg_d, **({} if device is None else {"device": device})}
            learner = cls(LearnerConfig.from_dict(cfg_d), sd["meta.obs_index"].cpu().numpy(), meta["state_dim"],
                          sd["meta.seeds"].tolist())
        except (KeyError, ValueError) as e:
            raise DataError(f"not a pfdrl learner checkpoint: {e}") from e
        learner.load_state_dict(sd)
        return learner

    def check_finite(self) -> str | None:
        """Name of the first tensor holding NaN or inf (divergence), or None."""
        named = {k: v for k, (v, _) in self._families().items()}
        named["alpha"] = self.alpha
        for name, p in (("actor", self.theta.flat), ("critic", self.mu.flat)):
            for k, v in self.optimizer.state.get(p, {}).items():
                named[f"adam.{name}.{k}"] = v
        for name, t in named.items():
            if t.is_floating_point() and not bool(torch.isfinite(t).all()):
                return name
        return None


def _available(device: str) -> bool:
    """Whether this machine has `device` (cpu, cuda[:K], mps)."""
    d = torch.device(device)
    if d.type == "cuda":
        return torch.cuda.is_available() and (d.index or 0) < torch.cuda.device_count()
    if d.type == "mps":
        return torch.backends.mps.is_available()
    return True


def greedy_policy(source: StackedMaddpg | Mapping[str, Tensor], run: int = 0
                  ) -> Callable[[np.ndarray], np.ndarray]:
    """A deterministic numpy policy obs [E, N, obs_dim] -> action [E, N, 2] float32 for one run.

    `source` is a learner or a state dict (e.g. loaded from a safetensors checkpoint); the
    actor weights are copied, so later training does not change the returned policy.
    """
    sd = source.state_dict() if isinstance(source, StackedMaddpg) else source
    try:
        n_layers = 1 + max(int(k[len("actor.eval.w"):]) for k in sd if k.startswith("actor.eval.w"))
        layers = [(sd[f"actor.eval.w{i}"][run].float().cpu().clone(),
                   sd[f"actor.eval.b{i}"][run].float().cpu().clone()[:, None, :]) for i in range(n_layers)]
    except (KeyError, IndexError, ValueError) as e:
        raise DataError(f"no actor for run {run} in this checkpoint: {e}") from e
    N, obs_dim = layers[0][0].shape[:2]
    encoding = checkpoint_config(sd)["obs_encoding"]

    def policy(obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs)
        if obs.ndim != 3 or obs.shape[1:] != (N, obs_dim):
            raise ValueError(f"obs must have shape [E, N={N}, obs_dim={obs_dim}], got {list(obs.shape)}")
        with torch.no_grad():
            x = encode(torch.as_tensor(obs, dtype=torch.float32).transpose(0, 1), N, encoding)  # [N, E, obs_dim]
            a = torch.tanh(nets.forward(layers, x)).transpose(0, 1)
        return np.clip(a.numpy(), -1.0, 1.0).astype(np.float32)

    return policy


def checkpoint_config(sd: Mapping[str, Tensor]) -> dict[str, Any]:
    """The LearnerConfig dict stored in a state dict, with fields older checkpoints predate.

    Fields missing from older checkpoints take `LEGACY_DEFAULTS` (what those versions did).
    """
    try:
        meta = json.loads(sd["meta.config"].cpu().numpy().tobytes().decode())
    except (KeyError, ValueError) as e:
        raise DataError(f"not a pfdrl learner checkpoint: {e}") from e
    return {**LEGACY_DEFAULTS, **meta["config"]}


RUNS_PER_PASS_CPU = 5  # best or tied in every state measured at paper-45 (docs/performance.md, session 8)


def run_passes(runs: int, device: torch.device, runs_per_pass: int | None = None) -> list[tuple[int, int]]:
    """Run ranges [(r0, r1)] a gradient step computes one after the other.

    `max(1, R // runs_per_pass)` passes of sizes differing by at most one. On the CPU the default
    is RUNS_PER_PASS_CPU: smaller passes keep more of their activations in the core's cache
    between the ops that write and read them, but each pass adds ~1 ms of fixed op overhead.
    At R = 10, paper-45, two passes of five runs took 4-7% less per step than one pass of ten
    on one thread (alone, or beside another training process, in the machine's slower and
    faster states) and the same on two threads; passes of two runs were 7% faster in the slower
    state but 0-4% slower in the faster one. On an AMD EPYC (Zen 1, 1 MiB L2) passes of 5 and
    one pass of 10 tied within 5% either way, passes of one run were 12-20% slower
    (docs/performance.md, session 11: `benchmarks/train_bench.py --step`). Elsewhere (a GPU
    wants the largest batches) the default is one pass of all runs.
    """
    if runs_per_pass is None:
        runs_per_pass = RUNS_PER_PASS_CPU if device.type == "cpu" else runs
    if runs_per_pass < 1:
        raise ValueError(f"runs_per_pass must be >= 1, got {runs_per_pass}")
    count = max(1, runs // runs_per_pass)
    bounds = [runs * i // count for i in range(count + 1)]
    return list(zip(bounds[:-1], bounds[1:], strict=True))
