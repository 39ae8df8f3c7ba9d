"""Every rule of docs/protocol.md's "Sequence numbers…" and "Device behaviour" sections (and the
waveform's), the checks of this suite that judge it, or why none does: `crawler conformance --list`.

A rule with no check says which of two it is. `UNTESTABLE`: the protocol gives a host no way to
bring it about (a power-on, a sensor, a cause that persists in the hardware). `NO_CHECK_YET`: a host
could test it through the protocol and this suite does not yet: a firmware that breaks it passes.
The table says which, so a reader knows what a CONFORMS does not cover.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["NO_CHECK_YET", "RULES", "UNTESTABLE", "Rule", "table_markdown"]

NO_CHECK_YET = "no check yet"
UNTESTABLE = "not testable through the protocol"

SEQ = "Sequence numbers, acknowledgements and timing"
STATES = "Device behaviour: States"
WATCHDOG = "Device behaviour: The watchdog"
LIMITS = "Device behaviour: Limits"
STREAMS = "Device behaviour: Streams and timing"
ORDER = "Device behaviour: The order of refusals"
ANSWERS = "Device behaviour: Answers to what a device does not expect"
WAVEFORM = "The waveform"


@dataclass(frozen=True, slots=True)
class Rule:
    name: str
    section: str
    rule: str
    checks: tuple[str, ...] = ()
    why_not: str = ""  # for a rule no check judges: UNTESTABLE or NO_CHECK_YET, then the reason

    def as_dict(self) -> dict[str, object]:
        return {
            "name": self.name,
            "section": self.section,
            "rule": self.rule,
            "checks": list(self.checks),
            "why_not": self.why_not or None,
        }


def _gap(reason: str) -> str:
    return f"{NO_CHECK_YET}: {reason}"


def _untestable(reason: str) -> str:
    return f"{UNTESTABLE}: {reason}"


RULES: tuple[Rule, ...] = (
    # Sequence numbers, acknowledgements and timing
    Rule("ack_echoes", SEQ, "each acked command answered by one Ack or Nack echoing command_id and seq",
         ("acked_within_10ms", "garbage_and_unknown_ids")),
    Rule("ack_within_10ms", SEQ, "the answer within 10 ms", ("acked_within_10ms",)),
    Rule("retry_answered_not_acted", SEQ, "the very command answered last, received again: answered again, "
         "not acted on twice", ("retry_answered_once",)),
    Rule("telemetry_seq", SEQ, "Telemetry.seq = sample index mod 256; sample k of every servo taken at the "
         "same instant", ("telemetry_zero_loss", "start_at_device_time", "estop_both_servos")),
    Rule("sample_clock_at_start", SEQ, "SampleClock(sample_index 0) when telemetry starts, before sample 0",
         ("sample_clock_cadence",)),
    Rule("sample_clock_cadence", SEQ, "SampleClock at least every 128 samples and once a second",
         ("sample_clock_cadence",)),
    Rule("time_sync", SEQ, "TimeSyncRequest answered at once, the host's time echoed, the device time of "
         "receipt", ("time_sync",)),
    Rule("device_clock", SEQ, "the device clock a free-running microsecond counter",
         ("time_sync", "telemetry_rate")),
    # States
    Rule("boot_at_most_1s", STATES, "BOOT lasts at most 1 s, then IDLE with the RESET bit and one Fault "
         "RESET", why_not=_untestable("a host cannot power the device on; `handshake` sees only a Status "
                                       "out of BOOT")),
    Rule("boot_refuses_acked", STATES, "in BOOT every acked command Nacked BAD_STATE (detail 0)",
         why_not=_untestable("BOOT cannot be entered through the protocol")),
    Rule("idle_nothing_moves", STATES, "in IDLE staging moves nothing until Start",
         ("start_at_device_time", "limits_refused")),
    Rule("setpoint_enters_direct", STATES, "the first Setpoint in IDLE enters DIRECT", ("direct_setpoints",)),
    Rule("start_commits_at_time", STATES, "Start commits every staged parameter at start_time_us, together",
         ("start_at_device_time",)),
    Rule("start_from_idle", STATES, "from IDLE each oscillator starts at φ = p, a = 0, o at the measured "
         "position (a soft start through α)", ("start_at_device_time", "phase_first_cycle")),
    Rule("start_while_running", STATES, "a Start while RUNNING or STOPPING adopts the newly staged targets "
         "smoothly", ("start_while_running",)),
    Rule("start_refused_limit", STATES, "Start refused Nack LIMIT (detail servo) beyond travel or speed",
         ("limits_refused",)),
    Rule("start_refused_nothing_staged", STATES, "Start refused Nack BAD_VALUE (detail servo) when a "
         "selected servo has nothing staged (no StageWaveform and StageShape since boot: no defaults)",
         ("limits_refused",)),
    Rule("start_mask_none", STATES, "a Start whose servo_mask selects none of the device's servos refused "
         "Nack BAD_SERVO detail 0xFF (absent servos' bits ignored)", ("limits_refused",)),
    Rule("deferred_start_idle", STATES, "until its commit time a deferred Start leaves the device IDLE; at "
         "the commit it enters RUNNING", ("start_at_device_time",)),
    Rule("start_refused_in_direct", STATES, "Start refused Nack BAD_STATE in DIRECT", ("direct_setpoints",)),
    Rule("start_time_past", STATES, "a Start more than 1 s late (the signed 32-bit difference) refused Nack "
         "TIME_PAST", ("limits_refused",)),
    Rule("start_late_commits", STATES, "a Start up to 1 s late commits at once",
         ("start_late_commits",)),
    Rule("stop_decays", STATES, "Stop stops every servo whatever its mask: amplitudes decay at α (STOPPING), "
         "IDLE below 1 µm", ("stop_decays_at_alpha",)),
    Rule("stop_cancels_pending_start", STATES, "Stop cancels a Start not yet committed, in every state "
         "(IDLE too)", ("limits_refused",)),
    Rule("stop_in_direct", STATES, "in DIRECT, Stop holds the last command (after the limits) and returns to "
         "IDLE at once", ("direct_setpoints",)),
    Rule("stop_elsewhere_changes_nothing", STATES, "in IDLE, FAULT and ESTOP a Stop changes nothing",
         ("latched_state", "limits_refused")),
    Rule("estop", STATES, "EStop unpowers the motors at once in any state, ESTOP latched, the ESTOP bit, one "
         "Fault ESTOP (servo 0xFF, value 0) when not already e-stopped", ("estop_both_servos",)),
    Rule("estop_any_length", STATES, "any intact frame of id 0x00 is an EStop, whatever its payload length",
         ("estop_any_length",)),
    Rule("latched_refuses", STATES, "FAULT and ESTOP Nack every acked command but ClearFault FAULT_LATCHED "
         "(detail the FaultCode, 0 if several)", ("estop_both_servos", "watchdog")),
    Rule("latched_serves", STATES, "in FAULT and ESTOP, GetInfo, TimeSyncRequest, Heartbeat, EStop and Stop "
         "are served; Setpoint is ignored", ("latched_state",)),
    Rule("fault_flag_every_servo", STATES, "in FAULT every servo's Telemetry flag FAULT is set, whichever "
         "the fault concerned", ("watchdog",)),
    Rule("hold_measured", STATES, "\"hold where they are\" (a fault, the watchdog, an EStop) is the measured "
         "position, not the command it was behind", ("overcurrent_faults",)),
    Rule("clear_fault", STATES, "ClearFault clears every latched bit; from FAULT or ESTOP the device enters "
         "IDLE, the servos holding", ("clear_fault",)),
    Rule("clear_fault_cause_persists", STATES, "ClearFault refused FAULT_LATCHED while a cause persists",
         why_not=_untestable("a current held above its limit or a hardware e-stop input needs the hardware")),
    Rule("clear_fault_running", STATES, "in RUNNING, STOPPING or DIRECT ClearFault is accepted and changes "
         "nothing else", ("clear_fault",)),
    Rule("reset_plant", STATES, "(PLANT_RESET) ResetPlant accepted only in IDLE, Nack BAD_STATE otherwise",
         ("reset_plant",)),
    Rule("staged_read_at_commit", STATES, "the staged values are read at the commit: a StageWaveform "
         "accepted between a deferred Start's Ack and its time is part of it", ("staged_at_commit",)),
    # The order of refusals
    Rule("refusal_order", ORDER, "length, then fields, then BOOT, then the latch, then the command's own "
         "rules: a bad length or field in FAULT or ESTOP is Nacked BAD_VALUE, not FAULT_LATCHED",
         ("latched_state", "limits_refused")),
    # The watchdog
    Rule("watchdog_disarmed_idle", WATCHDOG, "disarmed in IDLE: no trip however long the heartbeat pauses",
         ("watchdog",)),
    Rule("watchdog_disarmed_latched", WATCHDOG, "disarmed in FAULT and ESTOP (and BOOT)",
         ("latched_state",)),
    Rule("watchdog_trips", WATCHDOG, "armed in RUNNING and STOPPING: past the timeout the servos hold, Fault "
         "WATCHDOG (value the ms since the restart), FAULT, within the timeout plus one period",
         ("watchdog",)),
    Rule("watchdog_direct", WATCHDOG, "armed in DIRECT too; a Setpoint does not restart the window",
         ("watchdog_direct",)),
    Rule("watchdog_restarts", WATCHDOG, "the window restarts at a Heartbeat, an accepted ClearFault or "
         "ConfigureWatchdog, entering RUNNING or DIRECT", ("watchdog", "watchdog_direct")),
    Rule("watchdog_default", WATCHDOG, "500 ms from power-on until ConfigureWatchdog",
         why_not=_untestable("the device's power-on state is not the host's to bring about")),
    Rule("watchdog_range", WATCHDOG, "ConfigureWatchdog 10–10,000 ms; outside it Nack BAD_VALUE",
         ("garbage_and_unknown_ids",)),
    # Limits
    Rule("device_limits", LIMITS, "one DeviceLimits per servo after every DeviceInfo (and its DeviceTiming)",
         ("handshake",)),
    Rule("limits_absent_servo", LIMITS, "ConfigureLimits of a servo the device lacks: Nack BAD_SERVO naming "
         "it", ("limits_refused",)),
    Rule("limits_never_raised", LIMITS, "ConfigureLimits may lower the maxima, never raise them (Nack LIMIT)",
         ("limits_refused",)),
    Rule("commands_clipped", LIMITS, "commands clipped to ±travel and to the speed limit, Telemetry flag "
         "LIMITED", ("commands_clipped",)),
    Rule("overcurrent", LIMITS, "a current above the limit: Fault OVERCURRENT (mA) and FAULT, servos holding",
         ("overcurrent_faults",)),
    # Streams and timing
    Rule("status_rate", STREAMS, "Status at status_rate_hz in every state", ("status_rate", "latched_state")),
    Rule("telemetry_off_at_boot", STREAMS, "Telemetry off at boot until configured",
         why_not=_untestable("the device's power-on state is not the host's to bring about")),
    Rule("telemetry_rate", STREAMS, "Telemetry at the configured rate, every sample", ("telemetry_rate",
                                                                                       "telemetry_zero_loss")),
    Rule("telemetry_rate_divides", STREAMS, "a rate that is not a whole number of control periods: Nack "
         "BAD_VALUE (detail 1)", ("limits_refused",)),
    Rule("telemetry_mask_none", STREAMS, "a telemetry rate with a servo_mask selecting none of the device's "
         "servos: Nack BAD_SERVO detail 0xFF", ("limits_refused",)),
    Rule("session_boundary", STREAMS, "the ConfigureTelemetry's Ack before the new stream, which begins "
         "with SampleClock(0)", ("sample_clock_cadence",)),
    Rule("odometry", STREAMS, "(ODOMETRY) PERIODIC at 100 Hz in every state, distance since the last Start "
         "from IDLE", ("odometry_monotone",)),
    Rule("finish_line", STREAMS, "(FINISH_LINE) one event per run at the device time the sensor saw the "
         "robot", why_not=_untestable("a sensor must see the robot cross the line")),
    Rule("control_period", STREAMS, "a control period of 500–2000 µs dividing 10 ms, reported in "
         "DeviceTiming after DeviceInfo; at equal frequencies the phase difference exact",
         ("handshake", "phase_first_cycle")),
    # Answers to what a device does not expect
    Rule("unknown_id", ANSWERS, "an unknown id (or, on serial, a device → host id): Nack UNKNOWN_COMMAND, "
         "seq = the first payload byte; on CAN device → host ids ignored", ("garbage_and_unknown_ids",)),
    Rule("bad_length", ANSWERS, "an acked command of the wrong length: Nack BAD_VALUE detail 0xFF",
         ("garbage_and_unknown_ids",)),
    Rule("bad_field", ANSWERS, "a field out of range: Nack BAD_VALUE, detail the field's index",
         ("garbage_and_unknown_ids",)),
    Rule("unacked_bad_dropped", ANSWERS, "an unacked message with such an error dropped",
         ("garbage_and_unknown_ids",)),
    Rule("bad_frames_dropped", ANSWERS, "a bad CRC, bad COBS or over-long frame dropped; a running "
         "oscillator undisturbed", ("garbage_and_unknown_ids",)),
    Rule("bad_frames_comm_bit", ANSWERS, "and the fault bit COMM set (informational)",
         ("garbage_and_unknown_ids",)),
    Rule("comm_fault_once", ANSWERS, "one Fault COMM as the COMM bit is set, not one per bad frame; intact "
         "frames of a wrong length or value set no COMM", ("garbage_and_unknown_ids",)),
    # The waveform
    Rule("waveform_sinusoid", WAVEFORM, "x = a cos θ + o with the phase at 2πf; a and o reach A and O at α",
         ("start_at_device_time", "phase_first_cycle", "stop_decays_at_alpha")),
    Rule("waveform_duty", WAVEFORM, "the duty factor D: θ piecewise in φ, D the fraction moving from +a "
         "to −a", ("duty_factor",)),
    Rule("waveform_coupling", WAVEFORM, "the coupling k·sin(φ_j − φ_i − φ_ij), an explicit Euler step",
         ("waveform_coupling",)),
)  # fmt: skip


def table_markdown() -> str:
    """The table docs/conformance.md shows (a test keeps the two equal)."""
    lines = ["| rule | what the spec asks | judged by | section |", "|---|---|---|---|"]
    for r in RULES:
        judged = ", ".join(f"`{c}`" for c in r.checks) if r.checks else f"— *{r.why_not}*"
        lines.append(f"| `{r.name}` | {r.rule} | {judged} | {r.section} |")
    return "\n".join(lines) + "\n"
