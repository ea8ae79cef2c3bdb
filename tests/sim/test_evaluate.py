"""evaluate: the summary's rates and the per-episode progress line, on hand-built episodes."""

from __future__ import annotations

from services.sim.evaluate import outcome_line, summarise


def _ep(success: bool, flags: list[str], time_s: float | None, attempts: int) -> dict:
    return {"scenario": "systematic_banana_45", "object": "banana", "seed": 0, "success": success,
            "flags": flags, "time_s": time_s, "attempts": attempts}


def test_summary_rates_count_each_flag_over_all_episodes():
    eps = [_ep(True, [], 3.0, 1), _ep(True, [], 14.0, 2), _ep(False, ["drop"], None, 1),
           _ep(False, ["hand_contact", "timeout"], None, 0)]
    s = summarise(eps, 0.5, [100.0, 200.0], [])
    assert s["success_rate"] == 0.5
    assert s["success_rate_13s"] == 0.25  # 14 s is past HandoverSim's 13 s limit
    assert s["drop_rate"] == 0.25 and s["hand_contact_rate"] == 0.25 and s["timeout_rate"] == 0.25
    assert s["median_time_s"] == 8.5 and s["mean_attempts"] == 1.0
    assert s["latency_p50_ms"] == 150.0 and s["latency_wall_p50_ms"] is None


def test_outcome_line_says_what_happened():
    assert outcome_line(_ep(True, [], 3.94, 1)) == "success in 3.9 s, 1 attempt"
    assert outcome_line(_ep(False, ["drop", "timeout"], None, 2)) == "failed (drop, timeout), 2 attempts"
    assert outcome_line(_ep(False, [], None, 0)) == "failed (no success), 0 attempts"
