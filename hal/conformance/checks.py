"""The table that orders the checks. Each check is one small function in the module of its spec
area (`handshake`, `drive`, `streams`, `safety`); what they share is in `context`.

Every check takes the shared `Context` (the probe, what the handshake learnt, the oscillator run in
progress) and returns an `Outcome`: passed or not, the figure it measured, the limit it judged by.
The table order matters: checks leave the device in a known state for the next (IDLE, RUNNING or
latched) and share one oscillator run where that is the point (the soak runs the oscillator that
the Start check started; garbage is sent while it runs). Each check brings the device to the state
it needs itself (`Context.ensure_running`, `Context.recover_idle`), so any one can run alone.
"""

from __future__ import annotations

import firmware_protocol as fp
from hal.conformance.context import (
    SEC_ACKS,
    SEC_CLEAR,
    SEC_CLIP,
    SEC_DIRECT,
    SEC_ESTOP,
    SEC_GARBAGE,
    SEC_INFO,
    SEC_LATCHED,
    SEC_LIMITS,
    SEC_ODOMETRY,
    SEC_RESET,
    SEC_START,
    SEC_STOP,
    SEC_STREAMS,
    SEC_SYNC,
    SEC_WATCHDOG,
    SEC_WAVEFORM,
    Check,
    Context,
    Outcome,
    SuiteOptions,
)
from hal.conformance.drive import (
    check_duty,
    check_limits,
    check_phase,
    check_retarget,
    check_setpoint,
    check_start_late,
    check_start_time,
    check_stop_decay,
)
from hal.conformance.handshake import check_acked_latency, check_garbage, check_handshake, check_retry
from hal.conformance.limits import check_clipping, check_overcurrent
from hal.conformance.retarget import check_coupling, check_staged_at_commit
from hal.conformance.safety import (
    check_clear_fault,
    check_estop,
    check_estop_any_length,
    check_latched,
    check_reset_plant,
    check_watchdog,
    check_watchdog_direct,
)
from hal.conformance.streams import (
    check_odometry,
    check_sample_clock,
    check_status_rate,
    check_telemetry_rate,
    check_time_sync,
    check_zero_loss,
)

CURRENT_SENSE = fp.Capability.CURRENT_SENSE

__all__ = ["CHECKS", "Check", "Context", "Outcome", "SuiteOptions"]


CHECKS: tuple[Check, ...] = (
    Check("handshake", SEC_INFO, check_handshake),
    Check("retry_answered_once", SEC_ACKS, check_retry),
    Check("limits_refused", SEC_LIMITS, check_limits, fp.Capability.OSCILLATOR),
    Check("start_late_commits", SEC_START, check_start_late, fp.Capability.OSCILLATOR),
    Check("direct_setpoints", SEC_DIRECT, check_setpoint, fp.Capability.DIRECT_SETPOINT),
    Check("watchdog_direct", SEC_WATCHDOG, check_watchdog_direct, fp.Capability.DIRECT_SETPOINT),
    Check("commands_clipped", SEC_CLIP, check_clipping, fp.Capability.DIRECT_SETPOINT),
    Check("start_at_device_time", SEC_START, check_start_time, fp.Capability.OSCILLATOR),
    Check("phase_first_cycle", SEC_START, check_phase, fp.Capability.OSCILLATOR),
    Check("garbage_and_unknown_ids", SEC_GARBAGE, check_garbage, fp.Capability.OSCILLATOR),
    Check("telemetry_rate", SEC_STREAMS, check_telemetry_rate),
    Check("sample_clock_cadence", SEC_STREAMS, check_sample_clock),
    Check("telemetry_zero_loss", SEC_STREAMS, check_zero_loss),
    Check("status_rate", SEC_STREAMS, check_status_rate),
    Check("odometry_monotone", SEC_ODOMETRY, check_odometry, fp.Capability.ODOMETRY),
    Check("time_sync", SEC_SYNC, check_time_sync),
    Check("stop_decays_at_alpha", SEC_STOP, check_stop_decay, fp.Capability.OSCILLATOR),
    Check("start_while_running", SEC_START, check_retarget, fp.Capability.OSCILLATOR),
    Check("duty_factor", SEC_WAVEFORM, check_duty, fp.Capability.OSCILLATOR),
    Check("waveform_coupling", SEC_WAVEFORM, check_coupling, fp.Capability.OSCILLATOR),
    Check("staged_at_commit", SEC_START, check_staged_at_commit, fp.Capability.OSCILLATOR),
    Check("overcurrent_faults", SEC_CLIP, check_overcurrent, fp.Capability.OSCILLATOR | CURRENT_SENSE),
    Check("reset_plant", SEC_RESET, check_reset_plant, fp.Capability.PLANT_RESET | fp.Capability.OSCILLATOR),
    Check("watchdog", SEC_WATCHDOG, check_watchdog, fp.Capability.OSCILLATOR),
    Check("latched_state", SEC_LATCHED, check_latched),
    Check("clear_fault", SEC_CLEAR, check_clear_fault, fp.Capability.OSCILLATOR),
    Check("estop_both_servos", SEC_ESTOP, check_estop, fp.Capability.OSCILLATOR),
    Check("estop_any_length", SEC_ESTOP, check_estop_any_length, fp.Capability.OSCILLATOR),
    Check("acked_within_10ms", SEC_ACKS, check_acked_latency),
)
"""Every check, in the order they run (see the module docstring for why the order matters)."""
