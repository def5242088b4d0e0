"""LearnerConfig: every hyperparameter of the stacked MADDPG family, frozen and validated.

Each field is declared once, with `knob`: its default, its help line (the `pfdrl train` flags
and config.toml are generated from the dataclass) and the value a stored config that predates
it implies (`from_stored`). Defaults and their sources are listed in docs/learners.md (the
paper gives none). Validation happens in `__post_init__`, so an invalid config cannot exist;
each failure is one `UsageError` line naming the field. No torch import here.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from pfdrl_cli.errors import UsageError
from pfdrl_cli.learn.algos import ALGOS

RHOS = ("uniform", "buffer")
# where the personalised model theta*_n (eqs 17-18) goes: only into the soft target update
# (Algorithm 1), or into the local networks themselves (the second reading of eq 16)
PERSONALIZE = ("target-update", "replace-local")
# which soft target updates theta*_n feeds under personalize target-update: every one, mixing the
# current local nets with the global model held since the last aggregation (Algorithm 1 at any
# cadence), or only the one right after an aggregation (the other updates of a round take the local nets)
TARGET_MIXES = ("every-update", "aggregation")
SHIELDS = ("map", "off")  # mirrors pfdrl_cli.sim.shield.SHIELDS (no sim import here)
INITS = ("shared", "independent")
ENCODINGS = ("raw", "ego")  # mirrors pfdrl_cli.learn.encoding.ENCODINGS (no torch import here)
SHAPINGS = ("none", "hover")
TIME_INPUTS = ("none", "slot")
# what torch.device accepts for a CUDA GPU (no "cuda:x", "cuda:01"); also the CLI's --device check
CUDA_DEVICE = re.compile(r"cuda(:(0|[1-9][0-9]*))?")


def knob(default: Any, help: str, *, absent: Any, aliases: Mapping[str, str] | None = None) -> Any:
    """A LearnerConfig field: its default, its line of `pfdrl train --help`, and what a stored
    config (a log, checkpoint or resume file) that lacks it means: `absent` is what pfdrl did
    before the field existed (for the fields of the first version, their first default). Every
    field declares it (tests/test_learn_config.py fails otherwise), so adding a field never makes
    older runs refuse to resume or load as something they were not. `aliases` map values older
    versions wrote to today's names."""
    return field(default=default, metadata={"help": help, "absent": absent, "aliases": dict(aliases or {})})


@dataclass(frozen=True)
class LearnerConfig:
    algo: str = knob("pf-maddpg", "Algorithm: " + " | ".join(ALGOS) + " (docs/learners.md).",
                     absent="pf-maddpg")
    lr_actor: float = knob(1e-4, "Adam step size of the actors (eq 11).", absent=1e-4)
    lr_critic: float = knob(1e-3, "Adam step size omega of the critics (eq 10).", absent=1e-3)
    gamma: float = knob(0.95, "Discount factor gamma (eq 9), in [0, 1].", absent=0.95)
    n_step: int = knob(1, "TD target horizon: 1 = eq 9; k > 1 sums k discounted rewards before bootstrapping "
                       "(no off-policy correction).", absent=1)
    tau: float = knob(0.01, "Soft target-update coefficient tau (eqs 12-13), in (0, 1].", absent=0.01)
    batch_size: int = knob(256, "Minibatch size k (eqs 9-11), transitions.", absent=256)
    buffer_size: int = knob(100_000, "Replay buffer capacity per run, transitions.", absent=100_000)
    hidden: tuple[int, ...] = knob((64, 64), "Hidden layer widths of actors and critics, comma-separated "
                                   "(e.g. 64,64).", absent=(64, 64))
    grad_clip: float = knob(0.5, "Per-agent gradient-norm clip (0 disables).", absent=0.5)
    # before it existed the actor loss had no regulariser
    actor_reg: float = knob(1e-3, "Weight of mean(pre-tanh actor output^2) in the actor loss (openai/maddpg).",
                            absent=0.0)
    noise_std_start: float = knob(0.3, "Gaussian exploration noise std at episode 0 (action units).", absent=0.3)
    noise_std_end: float = knob(0.05, "Exploration noise std after the decay.", absent=0.05)
    noise_decay_episodes: int = knob(300, "Episodes of linear noise decay.", absent=300)
    lr_decay_episodes: int = knob(0, "Episodes of linear decay of both Adam step sizes to lr_end_ratio times their "
                                  "value, then constant; 0 = constant step sizes.", absent=0)
    lr_end_ratio: float = knob(0.1, "Step sizes after the decay, as a fraction of lr_actor and lr_critic, in [0, 1] "
                               "(read only with lr_decay_episodes > 0).",
                               absent=0.1)
    noise_corr: float = knob(0.0, "Slot-to-slot correlation rho of the exploration noise, in [0, 1): AR(1) "
                             "n_t = rho n_(t-1) + sqrt(1 - rho^2) eps_t, same std; 0 = white.", absent=0.0)
    warmup_steps: int = knob(1000, "Env steps of uniform random actions before learning starts.", absent=1000)
    update_every: int = knob(8, "Env steps between update rounds.", absent=8)
    updates_per_step: int = knob(4, "Gradient steps per update round.", absent=4)
    aggregate_every: int = knob(1, "Update rounds between federated aggregations (Algorithm 1: 1).", absent=1)
    alpha: float = knob(0.7, "PF-MADDPG mixing weight alpha (eqs 17-18) in [0, 1]; L:G = alpha:(1-alpha) "
                        "(the paper's best, 7:3).", absent=0.7)
    rho: str = knob("uniform", "Aggregation weights rho_n (eqs 14-15): uniform | buffer.", absent="uniform")
    personalize: str = knob("target-update", "Where PF-MADDPG's personalised model theta*_n goes: target-update "
                            "(Algorithm 1: only into the soft target update; the local nets stay local) | "
                            "replace-local (it replaces the local nets).", absent="target-update",
                            aliases={"target": "target-update", "eval": "replace-local"})  # pfdrl < 0.2's names
    # before it existed only the target update right after an aggregation took theta*_n
    target_mix: str = knob("every-update", "Which soft target updates take theta*_n under personalize "
                           "target-update: every-update (each mixes the current local nets with the global model of "
                           "the last aggregation, eqs 17-18: Algorithm 1 at any cadence, the effective alpha is "
                           "alpha) | aggregation (only the update after an aggregation; the round's other updates "
                           "take the local nets).", absent="aggregation")
    apf_lr: float = knob(0.01, "APF-MADDPG step size eta of the learned alpha_n.", absent=0.01)
    alpha_init: float = knob(0.5, "APF-MADDPG initial alpha_n.", absent=0.5)
    prox_mu: float = knob(0.01, "FedProx-MADDPG weight mu of the proximal term mu / 2 ||theta_n - "
                          "theta_global||^2 in each agent's local losses (0: F-MADDPG).", absent=0.0)
    # before these existed: one draw per agent, o_n as it is, eq 7's reward as it is, no shield
    agent_init: str = knob("shared", "Initial networks: shared (all N agents start from one actor and one "
                           "critic, FedAvg's common model) | independent (one draw per agent).", absent="independent")
    obs_encoding: str = knob("ego", "Network input encoding of o_n: raw (as the paper) | ego (relative to the UAV, "
                             "users sorted by distance).", absent="raw")
    shaping: str = knob("hover", "Learner reward: none (eq 7) | hover (eq 7 + gamma Phi(s') - Phi(s), Phi(s) = the "
                        "reward of hovering at s forever, or for shaping_horizon slots; potential-based, so the "
                        "optimal policy is unchanged).",
                        absent="none")
    shaping_horizon: int = knob(0, "Slots of hovering the shaping potential counts: Phi(s) = hover(s) (1 - gamma^H) "
                                "/ (1 - gamma); 0 = forever, hover(s) / (1 - gamma).", absent=0)
    shaping_discount: float = knob(0.0, "Discount g the shaping potential counts hovering at, in [0, 1): the "
                                   "potential's gamma becomes g (hover(s) / (1 - g) forever); 0 = gamma. Any "
                                   "potential keeps the optimal policy; the TD targets keep gamma.", absent=0.0)
    time_input: str = knob("none", "Time input of actors and critics: none (o_n and s as the paper) | slot (also "
                            "t / T, the slot's place in the episode: where demand moves on a schedule, positions "
                            "alone do not say which way it heads).", absent="none")
    shield: str = knob("map", "Action shield: map (keep moves inside the area, out of safe zones, psi apart) | "
                       "off (the raw actor).", absent="off")
    device: str = knob("cpu", "Torch device: cpu | cuda[:K] (cpu by default, with --resume too: a run does not "
                       "keep its device).", absent="cpu")

    def __post_init__(self) -> None:
        if isinstance(self.hidden, list):
            object.__setattr__(self, "hidden", tuple(self.hidden))
        for f in dataclasses.fields(self):  # values older versions wrote, under today's names
            value = getattr(self, f.name)
            if isinstance(value, str) and value in f.metadata["aliases"]:
                object.__setattr__(self, f.name, f.metadata["aliases"][value])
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
        _choice("target_mix", self.target_mix, TARGET_MIXES)
        _choice("shield", self.shield, SHIELDS)
        _choice("obs_encoding", self.obs_encoding, ENCODINGS)
        _choice("agent_init", self.agent_init, INITS)
        _choice("shaping", self.shaping, SHAPINGS)
        _choice("time_input", self.time_input, TIME_INPUTS)
        for name in ("lr_actor", "lr_critic", "tau", "batch_size", "buffer_size", "update_every",
                     "updates_per_step", "aggregate_every", "noise_decay_episodes", "n_step"):
            if getattr(self, name) <= 0:
                _bad(name, getattr(self, name), "> 0")
        for name in ("grad_clip", "actor_reg", "noise_std_start", "noise_std_end", "warmup_steps", "apf_lr",
                     "prox_mu", "shaping_horizon", "lr_decay_episodes"):
            if getattr(self, name) < 0:
                _bad(name, getattr(self, name), ">= 0")
        if not 0.0 <= self.noise_corr < 1.0:
            _bad("noise_corr", self.noise_corr, "in [0, 1)")
        for name in ("gamma", "tau", "alpha", "alpha_init", "lr_end_ratio"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                _bad(name, getattr(self, name), "in [0, 1]")
        if not 0.0 <= self.shaping_discount < 1.0:
            _bad("shaping_discount", self.shaping_discount, "in [0, 1) (0: gamma)")
        if self.shaping == "none" and self.shaping_discount != 0:
            _bad("shaping_discount", self.shaping_discount, "0 with shaping none (it sizes the hover potential)")
        if self.shaping == "none" and self.shaping_horizon != 0:
            _bad("shaping_horizon", self.shaping_horizon, "0 with shaping none (it sizes the hover potential)")
        if self.shaping != "none" and self.shaping_horizon == 0 and self.shaping_discount == 0 and self.gamma >= 1.0:
            _bad("gamma", self.gamma, f"< 1 with shaping {self.shaping} and shaping_horizon 0 (the potential is "
                 "hover / (1 - gamma))")
        if (not isinstance(self.hidden, tuple) or not self.hidden
                or any(isinstance(h, bool) or not isinstance(h, int) or h <= 0 for h in self.hidden)):
            _bad("hidden", self.hidden, "a non-empty list of positive integers")
        if self.batch_size > self.buffer_size:
            _bad("batch_size", self.batch_size, f"<= buffer_size ({self.buffer_size})")
        if self.device not in ("cpu", "mps") and not CUDA_DEVICE.fullmatch(self.device):
            _bad("device", self.device, "cpu, cuda[:K] or mps")

    def shaping_scale(self) -> float:
        """Phi(s) / hover(s): the discounted slots of hovering the potential counts (shaping hover),
        at the discount g = shaping_discount (gamma when 0)."""
        g = self.shaping_discount or self.gamma
        if self.shaping_horizon == 0:
            return 1.0 / (1.0 - g)
        if g == 1.0:
            return float(self.shaping_horizon)
        return (1.0 - g**self.shaping_horizon) / (1.0 - g)

    def noise_std(self, episode: int) -> float:
        """Exploration std for a 0-based training episode: linear decay, then constant."""
        frac = min(max(episode, 0) / self.noise_decay_episodes, 1.0)
        return self.noise_std_start + (self.noise_std_end - self.noise_std_start) * frac

    def lr_scale(self, episode: int) -> float:
        """The factor on lr_actor and lr_critic in a 0-based training episode: linear from 1 to
        lr_end_ratio over lr_decay_episodes, then constant (1 throughout when lr_decay_episodes is 0)."""
        if self.lr_decay_episodes == 0:
            return 1.0
        frac = min(max(episode, 0) / self.lr_decay_episodes, 1.0)
        return (1.0 - frac) + frac * self.lr_end_ratio

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> LearnerConfig:
        """A config from a mapping of fields (a config file, flags); missing fields take today's defaults."""
        unknown = sorted(set(d) - set(_KINDS))
        if unknown:
            raise UsageError(f"unknown learner option {unknown[0]!r} (known: {', '.join(_KINDS)})")
        return cls(**d)

    @classmethod
    def from_stored(cls, d: Mapping[str, Any], **overrides: Any) -> LearnerConfig:
        """The config a log, checkpoint or resume file holds: fields it lacks (it was written before
        they existed) take their `absent` value, what that version did, not today's default."""
        return cls.from_dict({**stored_absent(d), **d, **overrides})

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


def stored_absent(d: Mapping[str, Any]) -> dict[str, Any]:
    """The fields a stored config `d` lacks, with what their absence means (`knob`'s `absent`)."""
    return {f.name: f.metadata["absent"] for f in dataclasses.fields(LearnerConfig) if f.name not in d}


# Presets are override dicts on top of the dataclass defaults (docs/learners.md has their cost).
ALGORITHM_1_CADENCE = {"update_every": 1, "updates_per_step": 1, "aggregate_every": 1, "batch_size": 256}
PRESETS: dict[str, dict[str, Any]] = {
    # The default: the same number of gradient steps per slot / 2, in rounds that amortise overhead.
    "cpu": {},
    # Algorithm 1 as written: its cadence (after every slot one gradient step, one aggregation,
    # one target update), the paper's inputs o_n and s, eq 7 unshaped, the penalty as the only
    # constraint, one initial draw per agent (Algorithm 1 line 2), eq 11 without a regulariser.
    # What the paper leaves open keeps pfdrl's defaults (PAPER_REMAINING, docs/learners.md).
    "paper": {**ALGORITHM_1_CADENCE, "obs_encoding": "raw", "shaping": "none", "shield": "off",
              "agent_init": "independent", "actor_reg": 0.0, "n_step": 1, "rho": "uniform",
              "personalize": "target-update"},
    # Algorithm 1's cadence with pfdrl's other defaults (ego inputs, shaping, shield, shared init).
    "paper-cadence": dict(ALGORITHM_1_CADENCE),
    # CI: tiny buffer and batch, short warmup and decay.
    "smoke": {"buffer_size": 5_000, "batch_size": 32, "warmup_steps": 100, "update_every": 2,
              "updates_per_step": 1, "noise_decay_episodes": 40, "noise_std_start": 0.5},
}


# What `--preset paper` keeps of pfdrl's because the paper gives no value (docs/learners.md has the sources).
PAPER_REMAINING = ("Adam lr 1e-4 (actors) / 1e-3 (critics)", "gamma 0.95", "tau 0.01", "batch 256",
                   "buffer 100,000", "2x64 ReLU nets, tanh actor, torch's default init", "grad clip 0.5",
                   "Gaussian noise 0.3 -> 0.05 over 300 episodes", "1,000 uniform warm-up steps",
                   "other agents' actions from the buffer in eq 11")


# One line of help per knob, used to generate `pfdrl train` flags (--lr-actor ...) and the
# commented config.toml, so the parameter list is written once: the dataclass above.
HELP: dict[str, str] = {f.name: f.metadata["help"] for f in dataclasses.fields(LearnerConfig)}
