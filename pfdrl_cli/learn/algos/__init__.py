"""The algorithm registry: one entry per `--algo` value, the only list of algorithms in pfdrl.

The MADDPG family shares everything but what happens at a federated round (and, for some, a
term in the local losses); that part is a small aggregation rule, one module each in this
package (`Rule` in pfdrl_cli/learn/algos/<module>.py, see `base.AggregationRule`). This module
imports no torch: `--help`, config validation, `compare --algos`, the reports and the docs read
the names, summaries and roles below, and the rule's module is imported when a learner is built.
docs/extending.md shows how an algorithm is added.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

if TYPE_CHECKING:
    from pfdrl_cli.learn.algos.base import AggregationRule


@dataclass(frozen=True)
class Algorithm:
    name: str  # the --algo value, the run directory's and the report's label
    module: str  # pfdrl_cli.learn.algos.<module> holds its `Rule`
    summary: str  # one line for --help, reports and docs
    reference: str  # where the algorithm comes from
    options: tuple[str, ...] = ()  # LearnerConfig fields that only this algorithm reads
    # its part in the paper's Table 1: a baseline PF-MADDPG is compared against, the proposed
    # algorithm itself, or a variant (compared against MADDPG like every algorithm)
    table1: Literal["baseline", "proposed", "variant"] = "variant"
    traces: tuple[str, ...] = ()  # /pfdrl/train metrics whose course `compare` keeps and reports (apf: alpha)
    federated: bool = True  # its agents upload and download parameters (its Rule.federated; tested equal)

    def rule(self) -> type[AggregationRule]:
        """The aggregation rule's class (imports torch)."""
        cls: type[AggregationRule] = importlib.import_module(f"{__name__}.{self.module}").Rule
        return cls

    @property
    def sweeps_alpha(self) -> bool:
        """Whether `compare --alphas` multiplies this algorithm (it mixes with a fixed alpha)."""
        return "alpha" in self.options


ALGORITHMS: dict[str, Algorithm] = {a.name: a for a in (
    Algorithm("maddpg", "maddpg", "MADDPG: every agent trains its own actor and critic, no aggregation",
              "Lowe et al. 2017, Multi-Agent Actor-Critic for Mixed Cooperative-Competitive Environments",
              table1="baseline", federated=False),
    Algorithm("f-maddpg", "fmaddpg", "F-MADDPG: FedAvg of the actors and critics (eqs 14-15) replaces every "
              "agent's own at each federated round",
              "McMahan et al. 2017, Communication-Efficient Learning of Deep Networks from Decentralized Data",
              table1="baseline"),
    Algorithm("pf-maddpg", "pfmaddpg", "PF-MADDPG: each agent's personalised model alpha theta_n + (1 - alpha) "
              "theta_global (eqs 17-18) at each federated round (Algorithm 1)",
              "the paper (PF-MADDPG), Algorithm 1", options=("alpha", "personalize", "target_mix"), table1="proposed"),
    Algorithm("apf-maddpg", "apfmaddpg", "APF-MADDPG: PF-MADDPG with each agent's alpha_n learned online "
              "(APFL's gradient step on the mixing weight)",
              "Deng, Kamani & Mahdavi 2020, Adaptive Personalized Federated Learning",
              options=("alpha_init", "apf_lr", "personalize", "target_mix"), traces=("alpha",)),
    Algorithm("fedprox-maddpg", "fedprox", "FedProx-MADDPG: F-MADDPG whose local losses add the proximal term "
              "prox_mu / 2 ||theta_n - theta_global||^2 (actor and critic)",
              "Li et al. 2020, Federated Optimization in Heterogeneous Networks (FedProx)", options=("prox_mu",)),
)}
ALGOS: tuple[str, ...] = tuple(ALGORITHMS)
# the paper's Table 1: the proposed algorithm against its baselines
PROPOSED: str = next(a.name for a in ALGORITHMS.values() if a.table1 == "proposed")
BASELINES: tuple[str, ...] = tuple(a.name for a in ALGORITHMS.values() if a.table1 == "baseline")


def algorithm(name: str) -> Algorithm:
    """The registry entry of `name` (a valid LearnerConfig.algo)."""
    return ALGORITHMS[name]
