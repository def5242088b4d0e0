"""LearnerConfig: every hyperparameter of the stacked MADDPG family, frozen and validated.

Defaults and their sources are listed in docs/learners.md (the paper gives none). Validation
happens in `__post_init__`, so an invalid config cannot exist; each failure is one
`UsageError` line naming the field. No torch import here.
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass
from typing import Any

from pfdrl_cli.errors import UsageError

ALGOS = ("maddpg", "f-maddpg", "pf-maddpg", "apf-maddpg")
RHOS = ("uniform", "buffer")
PERSONALIZE = ("target", "eval")
SHIELDS = ("map", "off")  # mirrors pfdrl_cli.sim.shield.SHIELDS (no sim import here)
INITS = ("shared", "independent")
ENCODINGS = ("raw", "ego")  # mirrors pfdrl_cli.learn.encoding.ENCODINGS (no torch import here)
SHAPINGS = ("none", "hover")
# what torch.device accepts for a CUDA GPU (no "cuda:x", "cuda:01"); also the CLI's --device check
CUDA_DEVICE = re.compile(r"cuda(:(0|[1-9][0-9]*))?")


@dataclass(frozen=True)
class LearnerConfig:
    algo: str = "pf-maddpg"
    lr_actor: float = 1e-4  # Adam step for theta_n (eq 11)
    lr_critic: float = 1e-3  # omega in eq 10
    gamma: float = 0.95  # eq 8
    n_step: int = 1  # k-step TD targets (1 = eq 9 as written)
    tau: float = 0.01  # eqs 12-13
    batch_size: int = 256  # k in eqs 8-11
    buffer_size: int = 100_000  # transitions per run
    hidden: tuple[int, ...] = (64, 64)
    grad_clip: float = 0.5  # per-agent gradient-norm clip (0 disables)
    actor_reg: float = 1e-3  # weight of mean(pre-tanh actor output^2) in the actor loss (openai/maddpg)
    noise_std_start: float = 0.3  # Gaussian exploration noise, linear decay per episode
    noise_std_end: float = 0.05
    noise_decay_episodes: int = 300
    noise_corr: float = 0.0  # AR(1) correlation of the noise from slot to slot (0: white, as before)
    warmup_steps: int = 1000  # env steps of uniform random actions before learning
    update_every: int = 8  # env steps between update rounds
    updates_per_step: int = 4  # gradient steps per update round
    aggregate_every: int = 1  # update rounds between federated aggregations (Algorithm 1: 1)
    alpha: float = 0.7  # eqs 17-18, the paper's best L:G = 7:3
    rho: str = "uniform"  # eqs 14-15 weights
    personalize: str = "target"  # where theta*_n goes: target soft update or eval nets
    apf_lr: float = 0.01  # eta of the adaptive alpha (apf-maddpg)
    alpha_init: float = 0.5  # alpha_n at start (apf-maddpg)
    agent_init: str = "shared"  # one initial actor / critic per run for all N agents (FedAvg) | one each
    obs_encoding: str = "ego"  # network input: egocentric, users sorted by distance | o_n as is (raw)
    shaping: str = "hover"  # potential-based shaping of the learner's reward (none: eq 7 as is)
    shield: str = "map"  # project actions onto moves that keep 6c-6e (pfdrl_cli/sim/shield.py)
    device: str = "cpu"

    def __post_init__(self) -> None:
        if isinstance(self.hidden, list):
            object.__setattr__(self, "hidden", tuple(self.hidden))
        self.validate()

    def validate(self) -> None:
        """Raise one `UsageError` line naming the first bad field."""
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            kind = _KINDS[f.name]
            if kind is int and (isinstance(value, bool) or not isinstance(value, int)):
                _bad(f.name, value, "an integer")
            if kind is float and (isinstance(value, bool) or not isinstance(value, (int, float))):
                _bad(f.name, value, "a number")
            if kind is float and not math.isfinite(value):
                _bad(f.name, value, "finite")
            if kind is str and not isinstance(value, str):
                _bad(f.name, value, "a string")
        _choice("algo", self.algo, ALGOS)
        _choice("rho", self.rho, RHOS)
        _choice("personalize", self.personalize, PERSONALIZE)
        _choice("shield", self.shield, SHIELDS)
        _choice("obs_encoding", self.obs_encoding, ENCODINGS)
        _choice("agent_init", self.agent_init, INITS)
        _choice("shaping", self.shaping, SHAPINGS)
        for name in ("lr_actor", "lr_critic", "tau", "batch_size", "buffer_size", "update_every",
                     "updates_per_step", "aggregate_every", "noise_decay_episodes", "n_step"):
            if getattr(self, name) <= 0:
                _bad(name, getattr(self, name), "> 0")
        for name in ("grad_clip", "actor_reg", "noise_std_start", "noise_std_end", "warmup_steps", "apf_lr"):
            if getattr(self, name) < 0:
                _bad(name, getattr(self, name), ">= 0")
        if not 0.0 <= self.noise_corr < 1.0:
            _bad("noise_corr", self.noise_corr, "in [0, 1)")
        for name in ("gamma", "tau", "alpha", "alpha_init"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                _bad(name, getattr(self, name), "in [0, 1]")
        if self.shaping != "none" and self.gamma >= 1.0:
            _bad("gamma", self.gamma, f"< 1 with shaping {self.shaping} (its potential is r / (1 - gamma))")
        if (not isinstance(self.hidden, tuple) or not self.hidden
                or any(isinstance(h, bool) or not isinstance(h, int) or h <= 0 for h in self.hidden)):
            _bad("hidden", self.hidden, "a non-empty list of positive integers")
        if self.batch_size > self.buffer_size:
            _bad("batch_size", self.batch_size, f"<= buffer_size ({self.buffer_size})")
        if self.device not in ("cpu", "mps") and not CUDA_DEVICE.fullmatch(self.device):
            _bad("device", self.device, "cpu, cuda[:K] or mps")

    @property
    def federated(self) -> bool:
        return self.algo != "maddpg"

    def noise_std(self, episode: int) -> float:
        """Exploration std for a 0-based training episode: linear decay, then constant."""
        frac = min(max(episode, 0) / self.noise_decay_episodes, 1.0)
        return self.noise_std_start + (self.noise_std_end - self.noise_std_start) * frac

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> LearnerConfig:
        unknown = sorted(set(d) - set(_KINDS))
        if unknown:
            raise UsageError(f"unknown learner option {unknown[0]!r} (known: {', '.join(_KINDS)})")
        return cls(**d)

    @classmethod
    def from_preset(cls, preset: str = "cpu", **overrides: Any) -> LearnerConfig:
        """A preset's values with `overrides` on top (None values are ignored)."""
        if preset not in PRESETS:
            raise UsageError(f"unknown learner preset {preset!r} (known: {', '.join(PRESETS)})")
        merged = {**PRESETS[preset], **{k: v for k, v in overrides.items() if v is not None}}
        return cls.from_dict(merged)


_KINDS: dict[str, type] = {f.name: {"int": int, "float": float, "str": str}.get(str(f.type), tuple)
                           for f in dataclasses.fields(LearnerConfig)}


def _bad(name: str, value: Any, want: str) -> None:
    raise UsageError(f"learner option {name} must be {want}, got {value!r}")


def _choice(name: str, value: str, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        _bad(name, value, "one of " + ", ".join(allowed))


# What a config written before a field existed meant by leaving it out (runs being resumed,
# checkpoints being loaded): earlier versions trained raw inputs from independent inits on
# eq 7's reward as it is.
LEGACY_DEFAULTS: dict[str, Any] = {"obs_encoding": "raw", "agent_init": "independent", "n_step": 1,
                                   "shaping": "none"}


# Presets are override dicts on top of the dataclass defaults (docs/learners.md has their cost).
PRESETS: dict[str, dict[str, Any]] = {
    # Algorithm 1's cadence: after every slot one gradient step, one aggregation, batch 256.
    "paper": {"update_every": 1, "updates_per_step": 1, "aggregate_every": 1, "batch_size": 256},
    # The default: the same number of gradient steps per slot / 2, in rounds that amortise overhead.
    "cpu": {},
    # CI: tiny buffer and batch, short warmup and decay.
    "smoke": {"buffer_size": 5_000, "batch_size": 32, "warmup_steps": 100, "update_every": 2,
              "updates_per_step": 1, "noise_decay_episodes": 40, "noise_std_start": 0.5},
}


# One line of help per knob, used to generate `pfdrl train` flags (--lr-actor ...) and the
# commented config.toml, so the parameter list is written once: the dataclass above.
HELP: dict[str, str] = {
    "algo": "Algorithm: maddpg | f-maddpg | pf-maddpg | apf-maddpg.",
    "lr_actor": "Adam step size of the actors (eq 11).",
    "lr_critic": "Adam step size omega of the critics (eq 10).",
    "gamma": "Discount factor gamma (eq 9), in [0, 1].",
    "n_step": "TD target horizon: 1 = eq 9; k > 1 sums k discounted rewards before bootstrapping "
              "(no off-policy correction).",
    "tau": "Soft target-update coefficient tau (eqs 12-13), in (0, 1].",
    "batch_size": "Minibatch size k (eqs 9-11), transitions.",
    "buffer_size": "Replay buffer capacity per run, transitions.",
    "hidden": "Hidden layer widths of actors and critics, comma-separated (e.g. 64,64).",
    "grad_clip": "Per-agent gradient-norm clip (0 disables).",
    "actor_reg": "Weight of mean(pre-tanh actor output^2) in the actor loss (openai/maddpg).",
    "noise_std_start": "Gaussian exploration noise std at episode 0 (action units).",
    "noise_std_end": "Exploration noise std after the decay.",
    "noise_decay_episodes": "Episodes of linear noise decay.",
    "noise_corr": "Slot-to-slot correlation rho of the exploration noise, in [0, 1): AR(1) "
                  "n_t = rho n_(t-1) + sqrt(1 - rho^2) eps_t, same std; 0 = white.",
    "warmup_steps": "Env steps of uniform random actions before learning starts.",
    "update_every": "Env steps between update rounds.",
    "updates_per_step": "Gradient steps per update round.",
    "aggregate_every": "Update rounds between federated aggregations (Algorithm 1: 1).",
    "alpha": "PF-MADDPG mixing weight alpha (eqs 17-18) in [0, 1]; L:G = alpha:(1-alpha).",
    "rho": "Aggregation weights rho_n (eqs 14-15): uniform | buffer.",
    "personalize": "Where theta* goes: target (Algorithm 1: the target update) | eval (replaces the eval nets).",
    "apf_lr": "APF-MADDPG step size eta of the learned alpha_n.",
    "alpha_init": "APF-MADDPG initial alpha_n.",
    "agent_init": "Initial networks: shared (all N agents start from one actor and one critic, FedAvg's "
                  "common model) | independent (one draw per agent).",
    "obs_encoding": "Network input encoding of o_n: raw (as the paper) | ego (relative to the UAV, users "
                    "sorted by distance).",
    "shaping": "Learner reward: none (eq 7) | hover (eq 7 + gamma Phi(s') - Phi(s), Phi(s) = the reward of "
               "hovering at s forever; potential-based, so the optimal policy is unchanged).",
    "shield": "Action shield: map (keep moves inside the area, out of safe zones, psi apart) | off (the raw actor).",
    "device": "Torch device: cpu | cuda[:K] (cpu by default, with --resume too: a run does not keep its device).",
}
