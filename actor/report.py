"""The actor's counters and timings (`Actor.report()`: what `--stats-file` writes), one function per source."""

from __future__ import annotations

from typing import Any

from pvp4real.actor.inbox import BadMessages, Latest
from pvp4real.actor.pace import Pacer
from pvp4real.actor.steps import StepSender
from pvp4real.actor.weights import PolicyHolder

DRIVER_LOG = 5000  # the newest driver commands and base applications kept in the report


def delivery_part(sender: StepSender) -> dict[str, Any]:
    """Steps sent live, spooled, re-sent, delivered, dropped, damaged: acknowledged delivery's counters."""
    spool = sender.spool
    return {"sent_live": sender.sent_live, "spooled": sender.spooled, "resent": sender.resent,
            "spool_delivered": spool.delivered, "spool_dropped": spool.dropped, "spool_pending": len(spool),
            "spool_dropped_human": spool.dropped_human, "spool_replayed": spool.replayed,
            "durable_watermark": sender.watermark, "spool_damaged": spool.damaged,
            "spool_damaged_bytes": spool.damaged_bytes, "spool_lost_sent": spool.lost_sent,
            "lost_notices": sender.lost_notices, "spool_disk_full": spool.disk_full}


def guard_part(guard: dict[str, Any], bad: BadMessages, pid: int) -> dict[str, Any]:
    """The guard's takeover and safety counters, and the bad messages (the guard's rejected Takeovers too)."""
    takeovers = guard.get("takeovers", {})
    counts = dict(bad.counts)
    rejected = sum(takeovers.get(k, 0) for k in ("malformed", "oversized", "foreign"))
    if rejected:
        counts["takeover"] = rejected
    return {"bad_messages": counts, "takeovers": takeovers, "guard_pid": pid,
            "takeovers_per_teleop": guard.get("takeovers_per_teleop", {}), "guard_errors": guard.get("errors", 0),
            "takeovers_received": sum(takeovers.values()) - takeovers.get("ignored", 0),
            "nan_actions": guard.get("nan_actions", 0), "stops": guard.get("stops", 0),
            "engages": guard.get("engages", 0), "engage_latency_ms": guard.get("engage_latency_ms", [])}


def weights_part(policy: PolicyHolder, box: Latest) -> dict[str, Any]:
    weights = policy.stats
    return {"weights_received": box.received, "weights_version": policy.version, "weights_accepted": weights.accepted,
            "weights_rejected": weights.rejected, "weights_latency_ms": list(weights.latencies_ms),
            "weights_refused": policy.weights_refused, "weights_versions": list(weights.versions),
            "weights_frozen_out": weights.frozen_out, "weights_deltas": weights.deltas,
            "weights_without_base": weights.without_base, "policy_source": policy.source,
            "policy_hash": policy.policy_hash, "frozen": policy.frozen}


def driver_part(driver: Any) -> dict[str, Any]:
    return {"driver_commands": list(getattr(driver, "commands", []))[-DRIVER_LOG:],
            "base_timeouts": getattr(driver, "timeouts", 0),
            "base_applied": list(getattr(driver, "applied", []))[-DRIVER_LOG:]}


def clock_part(ticks: int, rate_hz: float, drive: tuple[float, float], pacer: Pacer | None) -> dict[str, Any]:
    """The achieved clock: simulated seconds (ticks / rate_hz) over the wall time the loop drove, and the
    paced waits (`pace`: time waited for the learner and the human, human_late, per-tick lag)."""
    drive_s = max(drive[1] - drive[0], 0.0)
    sim_s = ticks / rate_hz
    return {"drive_s": round(drive_s, 3), "sim_s": round(sim_s, 3),
            "speedup_achieved": round(sim_s / drive_s, 3) if drive_s > 0 else None,
            "paced": pacer is not None, "pace": pacer.report() if pacer is not None else {}}
