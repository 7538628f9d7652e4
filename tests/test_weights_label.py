"""One readable form of a weights version wherever a person sees one: `weights_label` ("v412 e4692")."""

from __future__ import annotations

from types import SimpleNamespace

from pvp4real.common import progress
from pvp4real.common.protocol import weights_label
from pvp4real.learner.publication import COUNTER_BITS, weights_version

EPOCH = 1_797_654_692  # a learner start's wall-clock second: the label keeps its last four digits
VERSION = weights_version(EPOCH, 412)


def test_the_label_is_the_counter_and_the_epochs_last_four_digits() -> None:
    assert weights_label(VERSION) == "v412 e4692"
    assert weights_label(weights_version(EPOCH + 1, 1)) == "v1 e4693"  # the next learner start
    assert weights_label(weights_version(EPOCH, (1 << COUNTER_BITS) - 1)) == f"v{(1 << COUNTER_BITS) - 1} e4692"
    assert weights_label(weights_version(10_007, 3)) == "v3 e0007"
    assert weights_label(0) == "v0 e0000" and weights_label(-1) == "none"


def test_the_learners_lines_show_the_label() -> None:
    report = {"weights_version": VERSION, "updates": 9, "transitions": 3}
    line = progress.learner_line(report, 1.5, "cpu")
    assert "weights v412 e4692 | device cpu" in line and str(VERSION) not in line
    summary = progress.learner_summary(report, "runs/x")
    assert "weights v412 e4692," in summary and str(VERSION) not in summary


def test_the_actors_lines_show_the_label() -> None:
    status = SimpleNamespace(steps=5, reason="", mode="policy", takeover_rate=0.0, weights_version=VERSION,
                             frozen=False, policy_hash="")
    line = progress.actor_line(status, {}, True, True, 2.0)
    assert "weights v412 e4692" in line and str(VERSION) not in line
    summary = progress.actor_summary({"weights_version": VERSION})
    assert "weights v412 e4692 (" in summary and str(VERSION) not in summary
