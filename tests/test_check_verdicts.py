"""Every check of a verify report with its verdict, failures first, and what failed in words."""

from harness.report import check_verdicts, failures_text


def section(passed, summary):
    return {"passed": passed, "summary": summary}


def test_failures_come_first_and_name_what_failed():
    report = {
        "checks": {
            "policy_error": section(True, [{"N": 5, "e": 0.01, "passed": True}]),
            "plant": section(
                False,
                [
                    {"plant": "p1", "c": 7, "ratio": 0.6, "passed": False},
                    {"plant": "p1", "c": 8, "ratio": 1.02, "passed": True},
                    {"plant": "p1", "c": 13, "ratio": 1.056, "passed": False},
                ],
            ),
            "bellman": section(True, [{"N": 5, "cost_gap_mean": 0.0, "passed": True}]),
            "anytime": section(
                False,
                [
                    {
                        "profile": "random",
                        "steps k >= fixed c": "197/200",
                        "overrun <= 1 cycle": True,
                        "k >= fixed c": False,
                    }
                ],
            ),  # fmt: skip
        }
    }
    rows = check_verdicts(report)
    assert [r["check"] for r in rows] == ["plant", "anytime", "policy_error", "bellman"]
    assert [r["verdict"] for r in rows] == [False, False, True, True]
    plant, anytime = rows[0], rows[1]
    assert plant["failing rows"] == "2 of 3"
    assert plant["what failed"] == "plant p1: L_policy/L_mpc - 1 = -40.00% at c = 7, +5.60% at c = 13"
    assert anytime["what failed"] == "profile random: k >= fixed c false (steps k >= fixed c 197/200)"
    assert rows[2]["what failed"] == "-" and rows[2]["failing rows"] == "0 of 1"


def test_rows_without_naming_columns_are_shown_whole():
    assert failures_text([{"N": 7, "e": 0.03, "passed": False}]) == "N = 7 (e 0.03)"
    bounds = failures_text([{"controls_checked": 10, "violations": 2, "passed": False}])
    assert bounds == "controls_checked 10, violations 2"
