"""README.md's status table is what `python -m tpo_jax.status` writes from the committed
report.json files, and its verdicts follow the stated rule. Reads JSON only: nothing trains or
compiles."""

import pytest

from tpo_jax import report, status


def test_readme_table_is_what_the_results_give():
  assert status.current() == status.block(), (
    "README.md's status table is not what the committed reports give: run `make report`"
  )


def test_every_table3_task_has_a_row_with_the_papers_numbers():
  text = status.block()
  for env, paper in report.PAPER_TABLE3.items():
    assert f"{paper[3]:.2f} → {paper[4]:.2f}" in text, env  # Table 3's Avg. columns, as printed
  assert text.count("not run yet") == len(set(report.PAPER_TABLE3) - {r.env for r in status.ROWS})


def _entry(play_p, policy_p, wins, n=5):
  """One seed set's report.json entry with only what the verdict reads."""
  return {
    "seeds": {"ppo": n, "tpo": n},
    report.RETURN_KEY: {"p_tpo_gt_ppo": {"p": play_p}, "paired": {"wins": n, "n": n}},
    report.EVAL_KEY: {"p_tpo_gt_ppo": {"p": policy_p}, "paired": {"wins": wins, "n": n}},
  }


def test_goal_needs_both_ps_and_four_twins_of_five():
  assert status.meets_goal(_entry(0.75, 0.75, 4))
  assert not status.meets_goal(_entry(0.74, 0.90, 5))  # the search's play short
  assert not status.meets_goal(_entry(0.90, 0.74, 5))  # the policy's P short
  assert not status.meets_goal(_entry(0.90, 0.90, 3))  # 3 of 5 twins


def test_verdict_words_and_goal_count():
  sets = [_entry(0.92, 1.00, 5), _entry(0.72, 0.80, 4)]  # the second misses the play's P
  pooled = _entry(0.82, 0.86, 9, n=10)
  assert status.verdict(pooled, sets) == "both actors ahead; goal met on 1 of 2 seed sets"
  assert status.verdict(_entry(0.5, 0.2, 1, n=2), [_entry(0.5, 0.2, 1, n=2)]) == (
    "search's play level, policy behind"  # two seeds: no goal judged
  )


@pytest.mark.parametrize(
  "x, text",
  [(-193.72, "−193.7"), (2014.85, "2014.8"), (-7.198, "−7.20"), (-0.05334, "−0.0533"),
   (-0.000370, "−0.000370"), (0.0, "0.0")],
)  # fmt: skip
def test_numbers(x, text):
  assert status.number(x) == text
