"""`make test`'s time budget, as a pytest plugin (tests/conftest.py loads it).

The budgets live in one place, pyproject.toml's [tool.pytest.ini_options]: `suite_budget_s` for
the wall time of the whole run and `test_budget_s` for one test's setup + call + teardown. The end
of every run prints one line with both; a run past either prints a loud warning naming the slow
tests, and never fails (the CI machines are noisy, and a slow test is a defect to see, not a red
build). Under pytest-xdist the controller sees every worker's reports and prints the line."""

import time

_START = time.time()
_TEST_SECONDS: dict[str, float] = {}


def pytest_addoption(parser):
  parser.addini(
    "suite_budget_s", "wall seconds `make test`'s pytest should stay within", default="480"
  )
  parser.addini(
    "test_budget_s", "seconds one test (setup + call + teardown) should stay within", default="60"
  )


def pytest_sessionstart(session):
  global _START
  _START = time.time()


def pytest_runtest_logreport(report):
  # On xdist's controller too: every worker's reports come through here.
  _TEST_SECONDS[report.nodeid] = _TEST_SECONDS.get(report.nodeid, 0.0) + report.duration


def pytest_terminal_summary(terminalreporter, exitstatus, config):
  if hasattr(config, "workerinput"):  # an xdist worker: the controller reports
    return
  suite_budget = float(config.getini("suite_budget_s"))
  test_budget = float(config.getini("test_budget_s"))
  wall = time.time() - _START
  over = sorted(((s, n) for n, s in _TEST_SECONDS.items() if s > test_budget), reverse=True)
  tr = terminalreporter
  line = (
    f"test time: {wall:.0f} s of wall against a budget of {suite_budget:.0f} s; "
    f"slowest test {max(_TEST_SECONDS.values(), default=0.0):.0f} s against {test_budget:.0f} s "
    "(pyproject.toml: suite_budget_s, test_budget_s)"
  )
  if wall <= suite_budget and not over:
    tr.write_sep("=", line, green=True)
    return
  tr.write_sep("!", "WARNING: over the test-time budget (not a failure)", yellow=True, bold=True)
  tr.write_line(line, yellow=True, bold=True)
  for seconds, nodeid in over:
    tr.write_line(f"  {seconds:6.1f} s  {nodeid}", yellow=True)
