"""A setting's meaning and range, declared once beside its default (a leaf module, no JAX).

    num_simulations: int = setting(32, "simulations per decision", at_least(1), symbol="S")

`check` enforces each field's `Rule` (config.validate, SearchConfig.__post_init__); the command
line's help (cli.py) is the same meaning and rule in words, so a range is written in one place.
Rules that tie two fields together stay in code beside the class.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable
from typing import Any


def _number(x: float) -> str:
  return f"{x:g}"


@dataclasses.dataclass(frozen=True)
class Rule:
  """The valid values of one field: one of `choices`, or numbers in [low, high] (`open_low`,
  `open_high`: that end itself excluded; high None: unbounded). `text` is how messages and help
  name the range."""

  low: float | None = None
  high: float | None = None
  open_low: bool = False
  open_high: bool = False
  choices: tuple[str, ...] = ()
  text: str = ""

  def __post_init__(self):
    if not self.text:
      object.__setattr__(self, "text", self._describe())

  def _describe(self) -> str:
    if self.choices:
      return f"one of {', '.join(self.choices)}"
    if self.high is None:
      if self.open_low and self.low == 0:
        return "positive"
      return f"{'>' if self.open_low else '>='} {_number(self.low)}"
    left, right = "(" if self.open_low else "[", ")" if self.open_high else "]"
    return f"in {left}{_number(self.low)}, {_number(self.high)}{right}"

  def holds(self, value: Any) -> bool:
    if self.choices:
      return value in self.choices
    if self.low is not None and not (value > self.low or (value == self.low and not self.open_low)):
      return False
    return self.high is None or value < self.high or (value == self.high and not self.open_high)


def at_least(low: float, note: str = "") -> Rule:
  rule = Rule(low=low)
  return dataclasses.replace(rule, text=f"{rule.text} ({note})") if note else rule


def positive() -> Rule:
  return Rule(low=0, open_low=True)


def within(low: float, high: float, open_low: bool = False, open_high: bool = False) -> Rule:
  return Rule(low=low, high=high, open_low=open_low, open_high=open_high)


def one_of(choices: tuple[str, ...]) -> Rule:
  return Rule(choices=tuple(choices))


def setting(default: Any, meaning: str, rule: Rule | None = None, symbol: str = "") -> Any:
  """A dataclass field with its meaning (for --help), its range and the paper's symbol."""
  return dataclasses.field(
    default=default, metadata={"meaning": meaning, "rule": rule, "symbol": symbol}
  )


def label(field: dataclasses.Field) -> str:
  """`name (symbol)`, as messages name a field."""
  symbol = field.metadata.get("symbol")
  return f"{field.name} ({symbol})" if symbol else field.name


def _shown(value: Any) -> str:
  return repr(value) if isinstance(value, str) else str(value)


def check(obj: Any, error: Callable[[str], Exception]) -> None:
  """Raises `error(message)` for the first field of dataclass `obj` outside its rule."""
  for field in dataclasses.fields(obj):
    rule = field.metadata.get("rule")
    value = getattr(obj, field.name)
    if rule is not None and not rule.holds(value):
      raise error(f"{label(field)} must be {rule.text}, got {_shown(value)}")


def meaning(field: dataclasses.Field) -> str:
  """`symbol: meaning, range` for --help (the field's own words; its name when it has none).
  A meaning that starts with its symbol already ("rho: the first rho*N ...", "c2, weight ...")
  is not prefixed again."""
  text = field.metadata.get("meaning") or field.name.replace("_", " ")
  symbol, rule = field.metadata.get("symbol"), field.metadata.get("rule")
  named = symbol and not re.match(rf"{re.escape(symbol)}\b", text)
  return (f"{symbol}: " if named else "") + text + (f", {rule.text}" if rule else "")
