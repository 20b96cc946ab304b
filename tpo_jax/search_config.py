"""The tree search's settings, their rules and what a decision costs in env steps.

A leaf module without JAX, so the command line (`config.validate`) checks search settings through
the same rules as `search.search` without building anything. `search.SearchConfig` is this class;
`config.Config.search` builds it from the run's config, the one place the two meet.
"""

from __future__ import annotations

import dataclasses

PRIORS = ("density", "uniform")  # search.PRIOR_FNS implements each
EXPANDS = ("all", "lazy")
STORAGES = ("edges", "nodes")
TEMPERATURE_MODES = ("threshold", "softmax", "greedy")
Q_TRANSFORMS = ("none", "minmax")  # tree.Q_TRANSFORM_FNS implements each
SIGMA_TARGETS = ("visits", "smoothed", "unbiased", "policy")  # tree.root_statistics


class SearchConfigError(ValueError):
  """A search setting out of its range; `reason` is the one-line message without the prefix."""

  def __init__(self, reason: str):
    super().__init__(f"SearchConfig: {reason}")
    self.reason = reason


@dataclasses.dataclass(frozen=True)
class SearchConfig:
  """Search settings; defaults are the paper's Table 2. Hashable, so usable as a static arg."""

  num_simulations: int = 32  # S per decision
  num_actions: int = 32  # K children sampled per node
  c_puct: float = 3.0  # exploration constant of Eq. (1)
  dirichlet_alpha: float = 1.75  # root noise eta ~ Dir(alpha)
  dirichlet_weight: float = 0.5  # omega: root prior = (1 - omega) * p + omega * eta
  discount: float = 0.99  # gamma of Eq. (2)
  prior: str = "density"  # "density": softmax of log pi(a_k|s) over K; "uniform": 1/K
  expand: str = "all"  # "all": step the K children at expansion; "lazy": step an edge on entry
  state_storage: str = "edges"  # "edges": keep children states; "nodes": keep node states only
  parallel_simulations: int = 1  # P leaves per round (virtual loss); 1 is paper-exact
  virtual_loss: float = 1.0  # pending visits per in-flight simulation (P > 1 only)
  temperature: float = 5.0  # tau: a move count for "threshold", a temperature for "softmax"
  temperature_mode: str = "threshold"  # how the played action is chosen from the visits
  q_transform: str = "none"  # "none": raw Q in PUCT (paper); "minmax": the tree's [0, 1] (MuZero)
  sigma_target: str = "visits"  # definition of sigma_TS (tree.root_statistics)
  clip_targets: bool = False  # mu_TS of the played (clipped to [-1, 1]) actions

  def __post_init__(self):
    def check(ok, message):
      if not ok:
        raise SearchConfigError(message)

    s, p = self.num_simulations, self.parallel_simulations
    check(s >= 1, f"num_simulations (S) must be >= 1, got {s}")
    check(self.num_actions >= 1, f"num_actions (K) must be >= 1, got {self.num_actions}")
    check(p >= 1 and s % p == 0, f"parallel_simulations {p} must divide num_simulations {s}")
    check(self.c_puct >= 0, f"c_puct must be >= 0, got {self.c_puct}")
    check(self.dirichlet_alpha > 0, f"dirichlet_alpha must be positive, got {self.dirichlet_alpha}")
    check(
      0 <= self.dirichlet_weight <= 1,
      f"dirichlet_weight must be in [0, 1], got {self.dirichlet_weight}",
    )
    check(0 <= self.discount <= 1, f"discount must be in [0, 1], got {self.discount}")
    check(self.virtual_loss >= 0, f"virtual_loss must be >= 0, got {self.virtual_loss}")
    for name, valid in (
      ("temperature_mode", TEMPERATURE_MODES),
      ("state_storage", STORAGES),
      ("prior", PRIORS),
      ("expand", EXPANDS),
      ("q_transform", Q_TRANSFORMS),
      ("sigma_target", SIGMA_TARGETS),
    ):
      value = getattr(self, name)
      check(value in valid, f"{name} must be one of {', '.join(valid)}, got {value!r}")
    if self.temperature_mode == "softmax":
      check(
        self.temperature > 0,
        f"temperature must be > 0 with temperature_mode softmax, got {self.temperature}",
      )
    else:
      check(self.temperature >= 0, f"temperature must be >= 0, got {self.temperature}")

  @classmethod
  def field_names(cls) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls))

  @property
  def num_nodes(self) -> int:
    return self.num_simulations + 1

  @property
  def num_rounds(self) -> int:
    return self.num_simulations // self.parallel_simulations

  @property
  def lazy(self) -> bool:
    return self.expand == "lazy"

  @property
  def stores_children(self) -> bool:
    """Whether the tree keeps every stepped child's state (else one state per node)."""
    return self.expand == "all" and self.state_storage == "edges"

  # -- cost: the one account of what a decision steps (sweep's estimate, bench_search) ---------
  def env_steps(self, batch_size: int = 1) -> int:
    """Env states one decision for `batch_size` envs steps inside the search.

    expand="all": B*K for the root plus B*P*K per round, B*K*(S+1) in all; state_storage="nodes"
    adds the B*P leaves re-derived per round (B*S). expand="lazy": B*P per round, B*S.
    """
    s, k = self.num_simulations, self.num_actions
    if self.lazy:
      return batch_size * s
    steps = batch_size * k * (s + 1)
    if not self.stores_children:
      steps += batch_size * s
    return steps

  @property
  def env_calls(self) -> int:
    """Sequential batched env calls one decision makes (the real step not counted).

    expand="all": the root's, then one per round (two with state_storage="nodes");
    expand="lazy": one per round.
    """
    if self.lazy:
      return self.num_rounds
    return 1 + self.num_rounds * (1 if self.stores_children else 2)
