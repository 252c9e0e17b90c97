"""The per-trial report: chunks read in episode order, and gaps to the ideal observer by hand."""

import json

import numpy as np
import pytest

from mbalchemy.agents import report


def _chunk(directory, start, returns):
  directory.mkdir(parents=True, exist_ok=True)
  (directory / f"{start:06d}.json").write_text(json.dumps(
      {"start": start, "trial_returns": returns, "wall_s": 1.0}))


def test_chunks_are_read_in_episode_order_up_to_the_first_gap(tmp_path):
  row = tmp_path / "chunks" / "planner_5"
  _chunk(row, 2, [[3.0] * 10])
  _chunk(row, 0, [[1.0] * 10, [2.0] * 10])
  _chunk(row, 5, [[9.0] * 10])  # After a missing chunk (episodes 3-4): not paired.
  returns = report.chunk_trial_returns(str(tmp_path), "planner_5")
  np.testing.assert_array_equal(returns[:, 0], [1.0, 2.0, 3.0])
  with pytest.raises(ValueError, match="no such sweep row"):
    report.chunk_trial_returns(str(tmp_path), "planner_6")
  _chunk(tmp_path / "chunks" / "late", 4, [[1.0] * 10])
  with pytest.raises(ValueError, match="no chunk starting at episode 0"):
    report.chunk_trial_returns(str(tmp_path), "late")


def test_per_trial_rows_pair_each_planner_with_the_ideal_observer_on_its_episodes():
  ideal = np.array([[10.0, 20.0], [14.0, 20.0], [99.0, 99.0]])
  oracle = ideal + 1.0
  planner = np.array([[8.0, 20.0], [13.0, 19.0]])  # Episodes 0 and 1 only.
  rows = report.per_trial_rows({"p": planner}, ideal, oracle)
  p, io, orc = rows
  assert (p["n"], io["n"], orc["n"]) == (2, 3, 3)
  np.testing.assert_allclose(p["per_trial"], [10.5, 19.5])
  np.testing.assert_allclose(p["gap"], [-1.5, -0.5])                # (-2 - 1) / 2, (0 - 1) / 2
  np.testing.assert_allclose(p["gap_se"], [0.5, 0.5])               # std ddof 1 / sqrt 2
  np.testing.assert_allclose([p["gap_total"], p["gap_total_se"]], [-2.0, 0.0], atol=1e-12)
  np.testing.assert_allclose(io["total"], (30 + 34 + 198) / 3)
  assert "gap" not in io and orc["per_trial"][0] == pytest.approx(io["per_trial"][0] + 1)
  md = report.per_trial_markdown(rows)
  assert "| p | 2 | 10.50 | 19.50 | 30.0 |" in md
  assert "| p | 2 | -1.50 ± 0.50 | -0.50 ± 0.50 | -2.0 ± 0.0 |" in md


def test_paired_to_differences_on_the_episodes_both_rows_hold():
  """By hand: b - a on the two episodes both hold, (1, -1) and (3, 1); a third episode of b alone
  is not paired; an unknown reference is refused."""
  a = np.array([[1.0, 2.0], [3.0, 4.0]])
  b = np.array([[2.0, 1.0], [6.0, 5.0], [50.0, 50.0]])
  (row,) = report.paired_to({"a": a, "b": b}, "a")
  assert (row["label"], row["n"]) == ("b", 2)
  np.testing.assert_allclose(row["diff"], [2.0, 0.0])
  np.testing.assert_allclose(row["diff_se"], [1.0, 1.0])          # std ddof 1 of (1, 3) / sqrt 2
  np.testing.assert_allclose([row["total"], row["total_se"]], [2.0, 2.0])  # totals 0 and 4
  assert "| b | 2 | +2.00 ± 1.00 | +0.00 ± 1.00 | +2.00 ± 2.00 |" in report.paired_markdown(
      [row], "a")
  with pytest.raises(ValueError, match="'c' is not one of the rows"):
    report.paired_to({"a": a}, "c")
