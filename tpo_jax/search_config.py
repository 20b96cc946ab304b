"""The tree search's settings, their rules and what a decision costs in env steps.

A leaf module without JAX, so the command line (`config.validate`) checks search settings through
the same rules as `search.search` without building anything. `search.SearchConfig` is this class;
`config.Config.search` is one, and its fields are flat on the command line and in config.json
(`num_simulations`, not `search.num_simulations`).
"""

from __future__ import annotations

import dataclasses

from tpo_jax import settings
from tpo_jax.settings import at_least, one_of, positive, setting, within

PRIORS = ("density", "uniform")  # search.PRIOR_FNS implements each
EXPANDS = ("all", "lazy")
STORAGES = ("edges", "nodes")
TEMPERATURE_MODES = ("threshold", "softmax", "greedy")
Q_TRANSFORMS = ("none", "minmax", "siblings")  # tree.Q_TRANSFORM_FNS implements each
SIGMA_TARGETS = ("visits", "smoothed", "unbiased", "policy", "bounded")  # tree.root_statistics
# Eq. (3), tree.regularized_policy, tree.softmax_weights, or mu itself
MEAN_TARGETS = ("visits", "regularized", "softmax", "policy")
TARGET_BASELINES = ("none", "uniform", "priors")  # tree.baselined_mean
LOOKAHEAD_AT = ("all", "root")  # which stepped children `lookahead` rolls out


# The paper's literal reading (raw Q in PUCT, sigma_TS from the visits), for
# `dataclasses.replace(SearchConfig(), **PAPER_LITERAL)`; docs/fidelity.md says why training
# departs from it.
PAPER_LITERAL = {"q_transform": "none", "sigma_target": "visits"}


class SearchConfigError(ValueError):
  """A search setting out of its range; `reason` is the one-line message without the prefix."""

  def __init__(self, reason: str):
    super().__init__(f"SearchConfig: {reason}")
    self.reason = reason


@dataclasses.dataclass(frozen=True)
class SearchConfig:
  """Search settings; defaults are the ones that train (Table 2, with the project's Q transform
  and sigma_TS: `PAPER_LITERAL` restores the paper's reading). Hashable, so usable as a static
  arg. Each field's meaning and range are declared beside it (settings.py): the command line's
  flags and help are made from them."""

  num_simulations: int = setting(32, "simulations per decision", at_least(1), "S")
  num_actions: int = setting(32, "children sampled per node", at_least(1), "K")
  c_puct: float = setting(3.0, "exploration constant of PUCT (Eq. 1)", at_least(0))
  dirichlet_alpha: float = setting(1.75, "root noise eta ~ Dir(alpha)", positive())
  dirichlet_weight: float = setting(
    0.5, "omega, weight of the root noise: prior = (1 - omega) p + omega eta", within(0, 1)
  )
  discount: float = setting(
    0.99, "gamma of the search's backups (Eq. 2), GAE and the reward scale", within(0, 1, True)
  )
  prior: str = setting(
    "density", "priors: density (softmax of log pi over the K) or uniform (1/K)", one_of(PRIORS)
  )
  expand: str = setting(
    "all", "all: step the K children at expansion; lazy: step an edge on entry", one_of(EXPANDS)
  )
  state_storage: str = setting(
    "edges", "edges: keep children states; nodes: keep node states only", one_of(STORAGES)
  )
  parallel_simulations: int = setting(
    1, "leaves per round (virtual loss); must divide S; 1 is paper-exact", at_least(1), "P"
  )
  virtual_loss: float = setting(
    1.0, "pending visits per in-flight simulation (P > 1 only)", at_least(0)
  )
  temperature: float = setting(
    5.0, "tau: a visit-count threshold (threshold mode) or a softmax temperature (> 0)", at_least(0)
  )
  temperature_mode: str = setting(
    "threshold", "how the played action is chosen from the visits", one_of(TEMPERATURE_MODES)
  )
  q_transform: str = setting(
    "minmax",
    "Q in PUCT: minmax (the tree's [0, 1], MuZero), siblings (per node, over its living"
    " children and its value, mctx) or none (raw, the paper)",
    one_of(Q_TRANSFORMS),
  )
  sigma_target: str = setting(
    "bounded",
    "definition of sigma_TS (tree.root_statistics, docs/fidelity.md)",
    one_of(SIGMA_TARGETS),
  )
  sigma_step: float = setting(
    0.02,
    "sigma_target=bounded: sigma_TS is the visits' unbiased spread, kept within a factor"
    " 1 +- sigma_step of the policy's std (at most this change per iteration)",
    within(0, 1),
  )
  mean_step: float = setting(
    0.0,
    "a trust region on mu_TS: its distance from the policy's mean at most mean_step policy"
    " stds per dimension (0: unbounded, the paper), so a target without signal moves the mean"
    " by at most that per iteration",
    at_least(0),
  )
  mean_target: str = setting(
    "visits",
    "weights of mu_TS over the root's children: visits (Eq. 3) or regularized (the policy the"
    " visits approximate, Grill et al. 2020); softmax: a softmax of the children's Q in units of"
    " their spread (q_temperature; MPPI's weights); policy: mu_TS is the searching policy's own"
    " mean, a control that keeps the search's play and sigma_TS and takes the search out of the"
    " mean's target (docs/fidelity.md)",
    one_of(MEAN_TARGETS),
  )
  q_temperature: float = setting(
    1.0,
    "mean_target=softmax: w_k ~ exp((Q_k - max Q) / (q_temperature * s)) over the root's"
    " children, s their Q's spread (median absolute deviation; small: the best child, large:"
    " their plain mean)",
    positive(),
  )
  target_baseline: str = setting(
    "none",
    "a control variate on mu_TS: less the children's mean under these weights (uniform: 1/K;"
    " priors: the root's, noise included), plus the policy's mean; unbiased, without the K"
    " draws' own scatter (none: Eq. 3 as written; docs/fidelity.md)",
    one_of(TARGET_BASELINES),
  )
  mean_child: bool = setting(
    False, "child 0 of every node is the policy's mean action (the other K - 1 sampled)"
  )
  child_std_scale: float = setting(
    1.0,
    "the children are drawn from N(mean, (scale * std)^2): 1 is the policy itself (the paper);"
    " < 1 samples them nearer the policy's mean (docs/search.md)",
    positive(),
  )
  lookahead: int = setting(
    0,
    "steps of the policy's mean rolled from every stepped child before the critic bootstraps"
    " it (0: v(s'), the paper); one more env call per step",
    at_least(0),
  )
  lookahead_at: str = setting(
    "all",
    "which children `lookahead` rolls out: all (every stepped child) or root (the root's K"
    " alone, deeper children valued by the critic; expand=all)",
    one_of(LOOKAHEAD_AT),
  )
  clip_targets: bool = setting(False, "mu_TS of the played actions, clipped to [-1, 1]")
  clip_mean: bool = setting(False, "mu_TS itself clipped to [-1, 1], after the average")
  play_target: bool = setting(
    False,
    "the env plays mu_TS (Eq. 3's target) instead of the most visited child (the paper's), so"
    " the policy's mean is fitted on the states a mean-like actor reaches (docs/fidelity.md)",
  )

  def __post_init__(self):
    settings.check(self, SearchConfigError)  # each field's own range
    s, p = self.num_simulations, self.parallel_simulations
    if s % p:
      raise SearchConfigError(f"parallel_simulations {p} must divide num_simulations {s}")
    if self.target_baseline != "none" and self.clip_targets:
      raise SearchConfigError(
        "target_baseline needs the unclipped children (clip_targets: their clipped mean is not"
        " centred on the policy's)"
      )
    if self.lookahead_at == "root" and self.lazy:
      raise SearchConfigError(
        "lookahead_at root needs expand all (lazy expansion steps the root's children one by one)"
      )
    if self.temperature_mode == "softmax" and self.temperature <= 0:
      raise SearchConfigError(
        f"temperature must be > 0 with temperature_mode softmax, got {self.temperature}"
      )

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
    lookahead=n steps every stepped child n more times (lookahead_at="root": the root's K only).
    """
    s, k, n = self.num_simulations, self.num_actions, self.lookahead
    if self.lazy:
      return batch_size * s * (1 + n)
    if self.lookahead_at == "root":
      steps = batch_size * k * ((s + 1) + n)
    else:
      steps = batch_size * k * (s + 1) * (1 + n)
    if not self.stores_children:
      steps += batch_size * s
    return steps

  @property
  def env_calls(self) -> int:
    """Sequential batched env calls one decision makes (the real step not counted).

    expand="all": the root's, then one per round (two with state_storage="nodes");
    expand="lazy": one per round. lookahead=n adds n calls wherever children are stepped (at
    the root's expansion alone with lookahead_at="root").
    """
    n = self.lookahead
    if self.lazy:
      return self.num_rounds * (1 + n)
    deep = 0 if self.lookahead_at == "root" else n
    return (1 + n) + self.num_rounds * ((1 if self.stores_children else 2) + deep)
