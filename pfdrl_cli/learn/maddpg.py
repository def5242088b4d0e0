"""StackedMaddpg: the MADDPG family for R runs x N agents at once; the algorithm is a rule object.

Shapes (R runs trained as one batched learner, N agents, G = R * N stacked networks):
    act:      obs [R, E, N, obs_dim] -> action [R, E, N, 2]
    observe:  state [R, E, S], action [R, E, N, 2], reward [R, E, N], next_state [R, E, S],
              terminated [R, E]
    params:   actors (the paper's theta) [G, P_actor], critics (mu) [G, P_critic]; row g = r * N + n.
Federated aggregation never crosses runs: rows are reshaped to [R, N, P] and averaged over N.

One gradient step (`_gradient_step`) reads top to bottom: sample -> eq 9 targets -> eq 10
critic loss and eq 11 actor loss from the same pre-update parameters (plus the rule's
`local_loss`, if any) -> autograd on the stacked per-layer leaves -> per-agent clip -> Adam
-> the soft target update (eqs 12-13). The algorithm's aggregation rule (pfdrl_cli/learn/algos/,
chosen by `config.algo` from the registry) gives the parameters that update takes: after a
round's last step on an aggregating round its `aggregate` (eqs 14-18), after every other step
its `between` (the local nets, or for PF-MADDPG under personalize target-update theta*_n from
the global models of the last aggregation: Algorithm 1 at every cadence, read in
pfdrl_cli/learn/algos/pfmaddpg.py).
Equations refer to the paper (docs/learners.md maps each to its line here). `StackedMaddpg`
implements `pfdrl_cli.learn.protocol.Learner`.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import torch

from pfdrl_cli.errors import DataError
from pfdrl_cli.learn import nets
from pfdrl_cli.learn.algos import algorithm
from pfdrl_cli.learn.algos.base import Round
from pfdrl_cli.learn.buffer import Batch, ReplayBuffer, run_keys
from pfdrl_cli.learn.config import LearnerConfig
from pfdrl_cli.learn.encoding import buffer_fields, ego_from_state, encode
from pfdrl_cli.learn.protocol import Metric, Metrics

Tensor = torch.Tensor

# The checkpoint format `state_dict` writes (in meta.config): 1 = pfdrl < 0.2 (no such entry),
# 2 = pfdrl 0.2 (algorithm state under the rule's own names; personalize target-update | replace-local).
CHECKPOINT_FORMAT = 2
# state-dict entries the R runs share (everything else has a leading run axis [R, ...])
_SHARED = ("adam.actor.step", "adam.critic.step", "counter.", "meta.config", "meta.obs_index", "buffer.ptr",
           "buffer.size")


class StackedMaddpg:
    """R independent runs of one algorithm, each with N agents, trained as one learner."""

    def __init__(self, config: LearnerConfig, obs_index: np.ndarray, state_dim: int,
                 seeds: Sequence[int] = (0,), episode_slots: int = 0) -> None:
        self.config = cfg = config
        obs_index = np.asarray(obs_index)
        if obs_index.ndim != 2 or obs_index.min() < 0 or obs_index.max() >= state_dim:
            raise ValueError(f"obs_index must be [N, obs_dim] indices into a state of size {state_dim}")
        self.seeds = [int(s) for s in seeds]
        if not self.seeds:
            raise ValueError("at least one run seed is needed")
        self.R, (self.N, self.obs_dim) = len(self.seeds), obs_index.shape
        self.G, self.state_dim = self.R * self.N, int(state_dim)
        # time_input slot: actors and critics also see t / T (one input after o_n's and s's); T is the
        # episode length the slot is measured against
        self.time = cfg.time_input == "slot"
        self.episode_slots = int(episode_slots)
        if self.time and self.episode_slots < 1:
            raise ValueError("time_input 'slot' needs episode_slots >= 1 (the episode length T)")
        extra = 1 if self.time else 0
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
            # orders (encoding.buffer_fields) read the users from the state's own block: o_n must keep both
            raise ValueError("obs_encoding 'ego' needs physics.observation_index's layout (own xy first, s's users)")
        # ego: critic n's action input is own-first too, in o_n's UAV order ([n] + the others in
        # index order), so row j of every critic's action weights means the same thing for every
        # agent and a parameter average (eqs 14-15) mixes like with like.
        self.uav_order = torch.as_tensor([[n] + [j for j in range(self.N) if j != n] for n in range(self.N)],
                                         dtype=torch.int64, device=dev)  # [N, N]
        self.critic_in = self.state_dim + extra  # the critic's state inputs (s, or its ego view, then t / T)
        self.actor_layout = nets.Layout((self.obs_dim + extra, *cfg.hidden, 2), self.G)
        self.critic_layout = nets.Layout((self.critic_in + 2 * self.N, *cfg.hidden, 1), self.G)
        # Each run draws its actors then its critics from a generator seeded by its seed only,
        # so run r's init is the same alone or stacked.
        gens = [torch.Generator().manual_seed(seed) for seed in self.seeds]
        shared = cfg.agent_init == "shared"
        actor = nets.init_flat(self.actor_layout, self.R, gens, shared).to(dev)
        critic = nets.init_flat(self.critic_layout, self.R, gens, shared).to(dev)
        self.actor = nets.Stack(self.actor_layout, actor)  # actor evaluation nets theta_n
        self.critic = nets.Stack(self.critic_layout, critic, split_first=self.critic_in)  # critic eval nets mu_n
        self.actor_target = actor.clone()  # theta'_n
        self.critic_target = critic.clone()  # mu'_n
        # fused Adam: measured fastest on 2 CPU threads (116 us vs 316 us foreach, 327 us for-loop)
        self.optimizer = torch.optim.Adam(
            [{"params": [actor], "lr": cfg.lr_actor}, {"params": [critic], "lr": cfg.lr_critic}], fused=True)
        self.rule = algorithm(cfg.algo).rule()(cfg, self.R, self.N, dev)
        # what the input encoding wants precomputed per stored transition (ego: the user orders)
        self.buffer = ReplayBuffer(self.R, cfg.buffer_size, self.state_dim, self.N, dev,
                                   derived=buffer_fields(cfg.obs_encoding, self.state_dim, self.N),
                                   required=("slot",) if self.time else ())
        self._window: list[tuple[np.ndarray, ...]] = []  # n-step: the last < n_step slots not yet stored
        self._noise: np.ndarray | None = None  # AR(1) exploration noise state [R, E, N, 2]
        self.keys = run_keys(torch.tensor(self.seeds, dtype=torch.int64)).to(dev)
        self.counters = {"updates": 0, "rounds": 0, "aggregations": 0, "samples": 0, "comm_bytes": 0}
        with torch.no_grad():
            self.rule.start(actor, critic, self.fedavg)

    # ---------------------------------------------------------------- acting and storing
    def act(self, obs: np.ndarray, noise_std: float = 0.0,
            generator: np.random.Generator | Sequence[np.random.Generator] | None = None,
            *, uniform: bool = False, slot: int | None = None) -> np.ndarray:
        """Actions [R, E, N, 2] float32 in [-1, 1] for obs [R, E, N, obs_dim] at episode slot `slot`
        (0-based, the same for all E envs; needed with time_input slot).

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
        if self.time and slot is None:
            raise ValueError("time_input 'slot' needs the episode slot of obs (act(..., slot=t))")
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
            if self.time:
                x = with_time(x, torch.full((self.G, E), float(slot or 0), device=self.device), self.episode_slots)
            a = torch.tanh(nets.forward(nets.views(self.actor.flat, self.actor_layout), x))
            act = a.view(R, N, E, 2).transpose(1, 2).cpu().numpy()
        if noise_std > 0:
            act = act + extra
        return np.clip(act, -1.0, 1.0).astype(np.float32)

    def begin_episode(self, episode: int) -> None:
        """Start 0-based training episode `episode` (the first of the E stepped together): restart
        the AR(1) exploration noise (a fresh draw) and set both Adam step sizes to the schedule's
        value for it (`LearnerConfig.lr_scale`), so a resumed run continues the schedule exactly."""
        if self._window:
            raise ValueError("n-step transitions are still pending: pass truncated= on an episode's last slot")
        self._noise = None
        scale = self.config.lr_scale(episode)
        actor_group, critic_group = self.optimizer.param_groups
        actor_group["lr"] = self.config.lr_actor * scale
        critic_group["lr"] = self.config.lr_critic * scale

    def warming_up(self, env_steps: int) -> bool:
        """True while actions should be uniform random (before `warmup_steps` env steps)."""
        return env_steps < self.config.warmup_steps

    def observe(self, state: np.ndarray, action: np.ndarray, reward: np.ndarray,
                next_state: np.ndarray, terminated: np.ndarray, truncated: np.ndarray | None = None,
                hover: np.ndarray | None = None, next_hover: np.ndarray | None = None,
                slot: int | None = None) -> None:
        """Store E transitions per run (shapes in the module doc); `terminated` is 0 on time limits.
        `slot` is the episode slot t of `state` (0-based; next_state's is t + 1), which the
        buffer keeps for time_input slot.

        shaping = "hover" (potential-based, Ng, Harada & Russell 1999) stores r + gamma Phi(s') -
        Phi(s) with Phi(s) = hover_reward(s) / (1 - gamma) (0 after a termination): `hover` and
        `next_hover` [R, E, N] are eq 7's reward of a slot spent hovering at s and at s'
        (`UavMecEnv.hover_reward`). Phi is the value of hovering at s forever with the users
        standing still, so the critics learn values relative to hovering and a move's gain
        appears in its own reward rather than only in bootstrapped values ~50x its size; the
        optimal policy of the discounted problem does not change (docs/learners.md). With
        shaping_horizon H > 0 the potential counts H slots of hovering instead,
        hover(s) (1 - gamma^H) / (1 - gamma) (`LearnerConfig.shaping_scale`): any potential keeps
        the optimal policy, and where users move hovering's value does not last forever.
        shaping_discount g > 0 counts the potential at g instead of gamma (hover(s) / (1 - g));
        the stored reward's gamma Phi(s') keeps the TD discount gamma.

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
            gamma, scale = self.config.gamma, self.config.shaping_scale()
            alive = 1.0 - np.asarray(terminated, dtype=np.float64)[..., None]
            phi, next_phi = np.asarray(hover) * scale, np.asarray(next_hover) * scale
            reward = np.asarray(reward, dtype=np.float64) + gamma * (alive * next_phi) - phi
        if self.time and slot is None:
            raise ValueError("time_input 'slot' needs the episode slot of state (observe(..., slot=t))")
        slots = np.full(np.shape(terminated), slot or 0, dtype=np.float32)  # [R, E]
        if self.config.n_step == 1:
            self.buffer.add(state, action, reward, next_state, terminated, slot=slots)
            return
        ends = np.asarray(truncated if truncated is not None else False)
        if ends.any() and not ends.all():
            raise ValueError("n-step returns need the envs of a batch to end their episodes together")
        self._window.append(tuple(np.array(v, dtype=np.float32) for v in (state, action, reward, terminated, slots)))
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
        for i, (_, _, reward, terminated, _) in enumerate(self._window):
            ret += (gamma ** i) * alive[..., None] * reward
            alive = alive * (1.0 - terminated)
        steps = np.full(alive.shape, len(self._window), dtype=np.float32)
        self.buffer.add(state0, action0, ret, next_state, 1.0 - alive, steps, self._window[0][4])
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
    def _expand(self, t: Tensor) -> Tensor:
        """[R, ...] -> [R * N, ...]: the same tensor for each of a run's N agents."""
        R, N = t.shape[0], self.N
        return t.unsqueeze(1).expand(R, N, *t.shape[1:]).reshape(R * N, *t.shape[1:])

    def _joint(self, action: Tensor) -> Tensor:
        """Critic action input [R * N, B, 2N] from the joint action [R, B, N, 2].

        raw: (a_1..a_N) for every agent n, as eq 8 writes it; ego: (a_n, then a_j for j != n in
        index order), the order of o_n's UAV block.
        """
        R, B, N = action.shape[0], action.shape[1], self.N
        if not self.ego:
            return self._expand(action.reshape(R, B, 2 * N))
        own_first = action.index_select(2, self.uav_order.reshape(-1)).view(R, B, N, 2 * N)  # [r, b, n, (j, xy)]
        return own_first.transpose(1, 2).reshape(R * N, B, 2 * N)

    def _per_agent(self, t: Tensor) -> Tensor:
        """[R, B, N, ...] -> [R * N, B, ...]."""
        return t.transpose(1, 2).reshape(t.shape[0] * self.N, t.shape[1], *t.shape[3:])

    def _obs(self, state: Tensor, order: Tensor | None = None, slot: Tensor | None = None) -> Tensor:
        """Actor input encode(o_n), o_n = s[obs_index[n]]: [R, B, S] -> [R * N, B, obs_dim], with
        time_input slot then t / T from `slot` [R, B] (-> [R * N, B, obs_dim + 1]).

        Gathering rows of s^T [R, S, B] copies whole rows; gathering columns of s is ~4x slower.
        With `raw` the result is a transposed view (fine for bmm). `order` [R, B, N, M] is the
        buffer's stored `user_order(state)` (ego): the sort is spared, and `ego_from_state`
        encodes straight from s (o_n is never gathered).
        """
        if order is not None:  # agents first, as the stacked rows r * N + n read them
            per_agent = order.transpose(1, 2).to(torch.int64, memory_format=torch.contiguous_format)
            x = ego_from_state(state, per_agent, self.uav_order)
        else:
            R, B = state.shape[:2]
            rows = state.transpose(1, 2).contiguous().index_select(1, self.obs_index.reshape(-1))
            x = encode(rows.view(R * self.N, self.obs_dim, B).transpose(1, 2), self.N, self.config.obs_encoding)
        return self._timed(x, slot)

    def _critic_state(self, state: Tensor, slot: Tensor | None) -> Tensor:
        """The critics' state input for `raw` [R, B, S] -> [R * N, B, S (+ 1: t / T with time_input slot)]
        (ego's is the encoded o_n, `_obs`)."""
        return self._timed(self._expand(state), slot)

    def _timed(self, x: Tensor, slot: Tensor | None) -> Tensor:
        """x [R * N, B, D] -> [R * N, B, D + 1] with t / T from slot [R, B] (time_input slot; else x)."""
        if not self.time:
            return x
        if slot is None:
            raise ValueError("time_input 'slot' needs the episode slot of each state")
        return with_time(x, self._expand(slot), self.episode_slots)

    def _split(self, critic: nets.Layers | nets.Stack) -> tuple[nets.Layers, Tensor, Tensor]:
        """(layers, w_0[:S], w_0[S:]) of critic parameters given as layers or a Stack."""
        if isinstance(critic, nets.Stack) and critic.split is not None:
            return critic.layers, critic.split[0], critic.split[1]
        layers = critic.layers if isinstance(critic, nets.Stack) else critic
        return layers, layers[0][0][:, : self.critic_in], layers[0][0][:, self.critic_in :]

    def _critic_pre(self, critic: nets.Layers | nets.Stack, state_g: Tensor, joint_action: Tensor) -> Tensor:
        """First-layer pre-activation of Q_n(s, a_1..a_N): b_0 + s @ w_0[:S] + a @ w_0[S:].

        The action term is added in place (baddbmm's backward keeps its inputs, not its addend):
        the same sums as out of place, without copying [G, B, H] once more."""
        layers, w0s, w0a = self._split(critic)
        return nets.affine(state_g, w0s, layers[0][1], "after").baddbmm_(joint_action, w0a)

    def _critic_tail(self, critic: nets.Layers, pre: Tensor) -> Tensor:
        """Q [G, B] from the first-layer pre-activation (minibatch rows: `bias` "after", nets.affine)."""
        return nets.forward(critic[1:], torch.relu(pre), bias="after").squeeze(-1)

    @torch.no_grad()
    def critic_values(self, state: np.ndarray | Tensor, action: np.ndarray | Tensor,
                      slot: np.ndarray | Tensor | None = None) -> np.ndarray:
        """Q_n(s, a_1..a_N) of every agent's critic [R, B, N] for states [R, B, S] and joint
        actions [R, B, N, 2] (the critics learn Q - Phi(s) under shaping hover); `slot` [R, B]:
        the states' episode slots (time_input slot)."""
        s = torch.as_tensor(state, dtype=torch.float32, device=self.device)
        a = torch.as_tensor(action, dtype=torch.float32, device=self.device)
        t = None if slot is None else torch.as_tensor(slot, dtype=torch.float32, device=self.device)
        R, B = s.shape[:2]
        state_g = self._obs(s, slot=t) if self.ego else self._critic_state(s, t)
        q = self._critic_tail(self.critic.layers, self._critic_pre(self.critic, state_g, self._joint(a)))
        return q.view(R, self.N, B).transpose(1, 2).cpu().numpy()

    def _prepare(self, batch: Batch) -> dict[str, Tensor]:
        """Per-agent views of a sampled batch of all R runs and the eq 9 targets y [R * N, B]."""
        (R, B), N, cfg = batch.state.shape[:2], self.N, self.config
        next_slot = batch.slot + batch.steps
        with torch.no_grad():
            obs_next = self._obs(batch.next_state, batch.derived.get("next_order"), next_slot)
            a_next = torch.tanh(nets.forward(nets.views(self.actor_target, self.actor_layout),
                                             obs_next, bias="after"))  # a'_j = pi'_j(o'_j)
            joint_next = self._joint(a_next.view(R, N, B, 2).transpose(1, 2))
            critic_t = nets.views(self.critic_target, self.critic_layout)
            state_next = obs_next if self.ego else self._critic_state(batch.next_state, next_slot)
            q_next = self._critic_tail(critic_t, self._critic_pre(critic_t, state_next, joint_next))
            reward = batch.reward.transpose(1, 2).reshape(R * N, B)
            not_done = 1.0 - self._expand(batch.terminated)
            if cfg.n_step == 1:
                y = reward + cfg.gamma * not_done * q_next  # eq 9 (bootstraps through time limits)
            else:  # k-step target: the stored reward is already sum_{i<k} gamma^i r_{t+i}
                y = reward + torch.pow(cfg.gamma, self._expand(batch.steps)) * not_done * q_next
        obs = self._obs(batch.state, batch.derived.get("order"), batch.slot)
        return {"obs": obs, "state": obs if self.ego else self._critic_state(batch.state, batch.slot),
                "joint_action": self._joint(batch.action),
                "own_action": self._per_agent(batch.action), "y": y}

    def _losses(self, actor: nets.Stack, critic: nets.Stack, x: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """Critic loss (eq 10) and actor loss (eq 11) per agent [G] from the same parameters.

        The actor loss uses a detached copy of the critic, so the gradient of the sum of all
        losses gives every agent the gradients of its own two: critic n gets nothing from the
        actor loss, and actor n's gradient flows only through critic n."""
        N = self.N
        layers, _, w0a = self._split(critic)
        pre = self._critic_pre(critic, x["state"], x["joint_action"])  # Q_n(s, a_1..a_N), buffer actions
        q = self._critic_tail(layers, pre)
        critic_loss = (x["y"] - q).pow(2).mean(1)  # eq 10
        # eq 11: Q_n(s, a_1..a_N) with a_n = pi_n(o_n) and a_j (j != n) from the buffer
        # (openai/maddpg). Swapping a_n in the joint action only changes the first layer by
        # (pi_n - a_n) @ w_0[rows of a_n], so that is all that is recomputed; row n uses critic n only.
        h = nets.forward(actor.layers, x["obs"], bias="after")  # [G, B, 2]: pre-tanh actor output
        pi = torch.tanh(h)
        if self.ego:  # own-first joint action: a_n is rows 0-1 for every agent
            w_own = w0a.detach()[:, :2]
        else:
            w_rnj = w0a.detach().reshape(-1, N, N, 2, w0a.shape[-1])  # [r, n, j, 2, H]
            w_own = w_rnj.diagonal(dim1=1, dim2=2).permute(0, 3, 1, 2).reshape(w0a.shape[0], 2, -1)  # j == n
        # in place on pre's memory (relu(pre) above has its own result, and nothing saved pre):
        # the same sums as a new tensor, one [G, B, H] copy fewer
        pre_pi = pre.detach().baddbmm_(pi - x["own_action"], w_own)
        frozen = [(w.detach(), b.detach()) for w, b in layers[1:]]
        q_pi = nets.forward(frozen, torch.relu_(pre_pi), bias="after").squeeze(-1)
        actor_loss = -q_pi.mean(1)
        if self.config.actor_reg > 0:  # keeps tanh out of saturation, as openai/maddpg's p_reg does
            actor_loss = actor_loss + self.config.actor_reg * h.pow(2).mean((1, 2))
        return critic_loss, actor_loss

    def _gradients(self, actor: nets.Stack, critic: nets.Stack, x: dict[str, Tensor],
                   extra: Callable[[nets.Stack, nets.Stack], Tensor | None] | None = None) -> tuple[Tensor, Tensor]:
        """The losses [G] at `actor` and `critic`, their gradients (autograd) written into the
        stacks' `grad`. Agent n's losses depend only on row n of either family, so the gradient
        of the sum of all losses is every agent's gradient of its own (eqs 10-11); `extra` adds
        a rule's term to the losses."""
        with torch.enable_grad():
            critic_loss, actor_loss = self._losses(actor, critic, x)
            total = critic_loss.sum() + actor_loss.sum()
            term = extra(actor, critic) if extra is not None else None
            if term is not None:
                total = total + term.sum()
            leaves_a, leaves_c = actor.leaves(), critic.leaves()
            grads = torch.autograd.grad(total, leaves_a + leaves_c)
        actor.write_grad(grads[: len(leaves_a)])
        critic.write_grad(grads[len(leaves_a) :])
        return critic_loss.detach(), actor_loss.detach()

    def _clip_per_agent(self, grad: Tensor) -> None:
        """clip_grad_norm_ semantics, but the norm is over each agent's own row."""
        coef = (self.config.grad_clip / (grad.norm(dim=1) + 1e-6)).clamp_(max=1.0)
        grad.mul_(coef[:, None])

    def _gradient_step(self) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
        """One gradient step of all runs; returns the losses [G] and the prepared batch."""
        cfg = self.config
        idx = self.buffer.sample_indices(self.keys, self.counters["samples"], cfg.batch_size)
        self.counters["samples"] += 1
        x = self._prepare(self.buffer.sample(idx))
        critic_loss, actor_loss = self._gradients(self.actor, self.critic, x, self.rule.local_loss)
        if cfg.grad_clip > 0:
            self._clip_per_agent(self.actor.grad)
            self._clip_per_agent(self.critic.grad)
        self.optimizer.step()
        self.counters["updates"] += 1
        return critic_loss, actor_loss, x

    # ---------------------------------------------------------------- eqs 12-18
    def fedavg(self, p: Tensor) -> Tensor:
        """theta_global = sum_n rho_n theta_n within each run (eqs 14-15), repeated to [G, P]."""
        R, N = self.R, self.N
        g = (p.view(R, N, -1) * self.rho().unsqueeze(-1)).sum(1, keepdim=True)
        return g.expand(R, N, p.shape[1]).reshape(self.G, p.shape[1])

    def _gradients_at(self, x: dict[str, Tensor]) -> Callable[[Tensor, Tensor], tuple[Tensor, Tensor]]:
        """Round.gradients for the round's last batch `x`: every agent's loss gradients at other parameters."""
        def at(actor: Tensor, critic: Tensor) -> tuple[Tensor, Tensor]:
            a = nets.Stack(self.actor_layout, actor.clone())
            c = nets.Stack(self.critic_layout, critic.clone(), split_first=self.critic_in)
            self._gradients(a, c, x)
            return a.grad, c.grad
        return at

    @torch.no_grad()
    def _target_update(self, aggregate: bool, x: dict[str, Tensor]) -> None:
        """Eqs 12-13 after a gradient step, from the parameters the rule gives: after an aggregation
        (`aggregate`) its eqs 14-18, after any other step `between` the aggregations. `x` is the
        step's prepared batch (APF-MADDPG's alpha step reads its losses)."""
        if aggregate:
            rnd = Round(self.actor.flat, self.critic.flat, self.fedavg, self._gradients_at(x))
            src_actor, src_critic = self.rule.aggregate(rnd)
            self.counters["aggregations"] += 1
            self.counters["comm_bytes"] += 2 * self.N * self.comm_bytes_per_agent
        else:
            src_actor, src_critic = self.rule.between(self.actor.flat, self.critic.flat)
        tau = self.config.tau
        self.actor_target.mul_(1 - tau).add_(src_actor, alpha=tau)  # eq 12
        self.critic_target.mul_(1 - tau).add_(src_critic, alpha=tau)  # eq 13

    @property
    def comm_bytes_per_agent(self) -> int:
        """float32 bytes one agent uploads (and, again, downloads) per aggregation."""
        return 4 * (self.actor_layout.per_net + self.critic_layout.per_net)

    # ---------------------------------------------------------------- the cadence
    def maybe_update(self, env_steps: int) -> Metrics | None:
        """Run an update round if `env_steps` (vectorised env steps so far) calls for one.

        A round is `updates_per_step` gradient steps, each followed by the soft target update;
        every `aggregate_every`-th round of a federated algorithm, the last one aggregates first
        (Algorithm 1), and communication is counted there. Returns None when no round ran, else
        the round's metrics: critic_loss and actor_loss [R, N] (means over the round), comm_bytes
        [R] (bytes up and down of all of a run's agents in this round), updates [R] (gradient
        steps), and the rule's own (e.g. alpha).
        """
        cfg = self.config
        if (env_steps < cfg.warmup_steps or env_steps % cfg.update_every != 0
                or len(self.buffer) < cfg.batch_size):
            return None
        aggregate = self.rule.federated and (self.counters["rounds"] + 1) % cfg.aggregate_every == 0
        comm_before = self.counters["comm_bytes"]
        critic_sum = torch.zeros(self.G, device=self.device)
        actor_sum = torch.zeros(self.G, device=self.device)
        k = cfg.updates_per_step
        for i in range(k):
            critic_loss, actor_loss, x = self._gradient_step()
            critic_sum += critic_loss
            actor_sum += actor_loss
            self._target_update(aggregate and i == k - 1, x)
        self.counters["rounds"] += 1
        R, N = self.R, self.N
        return {
            "critic_loss": Metric((critic_sum / k).view(R, N).cpu().numpy()),
            "actor_loss": Metric((actor_sum / k).view(R, N).cpu().numpy()),
            "comm_bytes": Metric(np.full(R, self.counters["comm_bytes"] - comm_before, dtype=np.float64), "sum",
                                 per_agent=False),
            "updates": Metric(np.full(R, k, dtype=np.float64), "sum", per_agent=False),
            **self.rule.metrics(),
        }

    def empty_metrics(self) -> Metrics:
        per_agent, per_run = np.zeros((self.R, self.N)), np.zeros(self.R)
        kinds = {"critic_loss": Metric(per_agent), "actor_loss": Metric(per_agent),
                 "comm_bytes": Metric(per_run, "sum", per_agent=False),
                 "updates": Metric(per_run, "sum", per_agent=False), **self.rule.metrics()}
        out = {}
        for name, m in kinds.items():
            value = np.asarray(m.value, dtype=np.float64)
            if m.reduce == "mean":
                value = np.full(value.shape, np.nan)
            elif m.reduce == "sum":
                value = np.zeros(value.shape)
            out[name] = Metric(value, m.reduce, m.per_agent)
        return out

    # ---------------------------------------------------------------- checkpoints
    def _families(self) -> dict[str, tuple[Tensor, nets.Layout]]:
        return {"actor.eval": (self.actor.flat, self.actor_layout),
                "actor.target": (self.actor_target, self.actor_layout),
                "critic.eval": (self.critic.flat, self.critic_layout),
                "critic.target": (self.critic_target, self.critic_layout)}

    def per_run(self, key: str) -> bool:
        return not key.startswith(_SHARED)

    def state_dict(self, include_buffer: bool = False) -> dict[str, Tensor]:
        """Flat name -> contiguous CPU tensor, ready for safetensors.

        Per-layer weights `actor.eval.w0` [R, N, in, out] and biases `actor.eval.b0` [R, N, out]
        (likewise actor.target, critic.eval, critic.target); Adam moments `adam.actor.exp_avg`
        [R, N, P] (each row in the layer order of nets.Layout) and `adam.actor.step`; the
        aggregation rule's state under its own names (alpha [R, N] for pf- and apf-maddpg);
        `counter.*`; `rng.keys` (the buffer sampler's state with counter.samples); and `meta.*`
        (config JSON as uint8, obs_index, seeds) so that `from_state_dict` can rebuild the
        learner alone. The replay buffer is included only when asked (~85 MB per run at
        paper-45, copied; training's checkpoint takes views of it instead, to save memory).
        Entries with a leading run axis are those `per_run` names.
        """
        R, N = self.R, self.N
        out: dict[str, Tensor] = {}
        for name, (flat, layout) in self._families().items():
            for i, (w, b) in enumerate(nets.views(flat.detach(), layout)):
                out[f"{name}.w{i}"] = w.reshape(R, N, *w.shape[1:]).cpu().clone()
                out[f"{name}.b{i}"] = b.reshape(R, N, -1).cpu().clone()
        for name, p in (("actor", self.actor.flat), ("critic", self.critic.flat)):
            for k, v in self.optimizer.state.get(p, {}).items():
                out[f"adam.{name}.{k}"] = (v.view(R, N, -1) if v.dim() == 2 else v).cpu().clone()
        out.update(self.rule.state_dict())
        out["rng.keys"] = self.keys.cpu().clone()
        for k, v in self.counters.items():
            out[f"counter.{k}"] = torch.tensor(v, dtype=torch.int64)
        meta = json.dumps({"config": self.config.to_dict(), "state_dim": self.state_dim,
                           "episode_slots": self.episode_slots, "format": CHECKPOINT_FORMAT}).encode()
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
                for name, p in (("actor", self.actor.flat), ("critic", self.critic.flat)):
                    prefix = f"adam.{name}."
                    st = {k[len(prefix):]: v.to(self.device).clone() for k, v in sd.items() if k.startswith(prefix)}
                    if st:
                        for k in ("exp_avg", "exp_avg_sq"):
                            st[k] = st[k].reshape(p.shape)
                        self.optimizer.state[p] = st
                    else:
                        self.optimizer.state.pop(p, None)
                self.rule.load_state_dict(sd)
                self.keys.copy_(sd["rng.keys"])
            for k in self.counters:
                self.counters[k] = int(sd[f"counter.{k}"])
            if "buffer.size" in sd:
                self.buffer.load_state_dict(dict(sd))
        except (KeyError, RuntimeError, ValueError, OverflowError) as e:  # the last two: int() of a NaN / inf count
            raise DataError(f"checkpoint does not match this learner: {e}") from e

    @classmethod
    def from_state_dict(cls, sd: Mapping[str, Tensor], device: str | None = None) -> StackedMaddpg:
        """Rebuild a learner (config, sizes, seeds) from a state dict alone and load it.

        `device` None: the device it was trained on, or the CPU where that is a GPU this machine lacks
        (a checkpoint from a GPU machine opens on a laptop, or on a machine with fewer GPUs)."""
        try:
            meta = _meta(sd)
            cfg = checkpoint_config(sd)
            if device is None and not _available(cfg.device):
                device = "cpu"
            if device is not None:
                cfg = LearnerConfig.from_dict({**cfg.to_dict(), "device": device})
            learner = cls(cfg, sd["meta.obs_index"].cpu().numpy(), meta["state_dim"], sd["meta.seeds"].tolist(),
                          int(meta.get("episode_slots", 0)))  # absent: from before time_input
        except (KeyError, ValueError) as e:
            raise DataError(f"not a pfdrl learner checkpoint: {e}") from e
        learner.load_state_dict(sd)
        return learner

    def check_finite(self) -> str | None:
        """Name of the first tensor holding NaN or inf (divergence), or None."""
        named = {k: v for k, (v, _) in self._families().items()}
        named.update(self.rule.state_dict())
        for name, p in (("actor", self.actor.flat), ("critic", self.critic.flat)):
            for k, v in self.optimizer.state.get(p, {}).items():
                named[f"adam.{name}.{k}"] = v
        for name, t in named.items():
            if t.is_floating_point() and not bool(torch.isfinite(t).all()):
                return name
        return None


def with_time(x: Tensor, slot: Tensor, episode_slots: int) -> Tensor:
    """x [G, B, D] -> [G, B, D + 1]: the time input t / T appended, from slot [G, B] (0-based)."""
    return torch.cat([x, (slot / episode_slots).unsqueeze(-1).to(x.dtype)], dim=-1)


def _available(device: str) -> bool:
    """Whether this machine has `device` (cpu, cuda[:K], mps)."""
    d = torch.device(device)
    if d.type == "cuda":
        return torch.cuda.is_available() and (d.index or 0) < torch.cuda.device_count()
    if d.type == "mps":
        return torch.backends.mps.is_available()
    return True


def greedy_policy(source: StackedMaddpg | Mapping[str, Tensor], run: int = 0
                  ) -> Callable[[np.ndarray, int], np.ndarray]:
    """A deterministic numpy policy (obs [E, N, obs_dim], slot t) -> action [E, N, 2] float32 for one run
    (the slot, 0-based, is read by actors trained with time_input slot; the rollout's PolicyFn).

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
    cfg, T = checkpoint_config(sd), int(_meta(sd).get("episode_slots", 0))
    timed = cfg.time_input == "slot"
    N, obs_dim = layers[0][0].shape[0], layers[0][0].shape[1] - (1 if timed else 0)
    if timed and T < 1:
        raise DataError("the checkpoint's actors take the slot (time_input slot) but it records no episode_slots")

    def policy(obs: np.ndarray, t: int) -> np.ndarray:
        obs = np.asarray(obs)
        if obs.ndim != 3 or obs.shape[1:] != (N, obs_dim):
            raise ValueError(f"obs must have shape [E, N={N}, obs_dim={obs_dim}], got {list(obs.shape)}")
        with torch.no_grad():
            x = encode(torch.as_tensor(obs, dtype=torch.float32).transpose(0, 1), N, cfg.obs_encoding)  # [N, E, D]
            if timed:
                x = with_time(x, torch.full(x.shape[:2], float(t)), T)
            a = torch.tanh(nets.forward(layers, x)).transpose(0, 1)
        return np.clip(a.numpy(), -1.0, 1.0).astype(np.float32)

    return policy


def _meta(sd: Mapping[str, Tensor]) -> dict[str, Any]:
    """The JSON of `meta.config`, checked for a checkpoint format this version reads."""
    try:
        meta = json.loads(sd["meta.config"].cpu().numpy().tobytes().decode())
    except (KeyError, ValueError) as e:
        raise DataError(f"not a pfdrl learner checkpoint: {e}") from e
    fmt = meta.get("format", 1)  # pfdrl < 0.2 wrote no format
    if not isinstance(fmt, int) or not 1 <= fmt <= CHECKPOINT_FORMAT:
        raise DataError(f"checkpoint format {fmt!r} was written by a newer pfdrl; this version reads "
                        f"formats 1 to {CHECKPOINT_FORMAT} (upgrade pfdrl)")
    T = meta.get("episode_slots", 0)  # absent: from before time_input
    if isinstance(T, bool) or not isinstance(T, int) or not 0 <= T <= 1_000_000:
        raise DataError(f"checkpoint episode_slots {T!r} is not an episode length (an integer, 0 to 1000000)")
    return dict(meta)


def checkpoint_config(sd: Mapping[str, Tensor]) -> LearnerConfig:
    """The LearnerConfig stored in a state dict; fields older checkpoints predate take what those
    versions did (`LearnerConfig.from_stored`)."""
    return LearnerConfig.from_stored(_meta(sd)["config"])
