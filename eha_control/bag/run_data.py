"""A recorded run read back: the bag's samples joined into per-sample arrays (no rclpy).

Per-sample series are joined on the sample stamp (the contract stamps every message with the
sample it belongs to).  x1 is the noise-free ``sim/ground_truth`` position when the bag has it
(as ``eha sim`` uses the true state), else the measured ``joint_states`` position.  t = 0 is
the first sample (simulated time starts at 0 in lockstep mode).
"""

from __future__ import annotations

import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from eha_control.bag.errors import BagError
from eha_control.params import ParamError, load_params, parse_override

__all__ = ['RunData', 'load_run']


_SIM_TIME_MAX_NS = 10**15  #: stamps below ~11.6 days since the epoch are simulated time


@dataclass
class RunData:
    """The run as per-sample arrays on the time base ``t`` [s] (complete samples only)."""

    t: np.ndarray
    x1: np.ndarray
    x1d: np.ndarray
    u: np.ndarray
    mL: np.ndarray | None = None
    mL_hat: np.ndarray | None = None
    tau: np.ndarray | None = None
    tau_hat: np.ndarray | None = None
    x1_source: str = ''
    facts: dict[str, Any] = field(default_factory=dict)


def _pct(values: Sequence[float]) -> dict[str, float] | None:
    if not len(values):
        return None
    a = np.asarray(values, dtype=float)
    p = np.percentile(a, [50, 90, 99])
    return {'p50': float(p[0]), 'p90': float(p[1]), 'p99': float(p[2]), 'max': float(a.max()),
            'n': len(a)}


def match_topics(names: Sequence[str], ns: str | None) -> dict[str, str]:
    """contract topic name -> bag topic name (relative ones under one namespace)."""
    from eha_msgs_py.contract import JOINT_STATES, TOPICS

    out: dict[str, str] = {}
    if ns is None:
        roots = sorted({n[: -len(JOINT_STATES.name)] for n in names
                        if n.endswith('/' + JOINT_STATES.name)})
        if len(roots) > 1:
            msg = (f'the bag holds {JOINT_STATES.name} in several namespaces '
                   f'({", ".join(r.rstrip("/") or "/" for r in roots)}); choose one with --ns')
            raise ValueError(msg)
        prefix = roots[0] if roots else '/'
    else:
        prefix = '/' + ns.strip('/') + '/' if ns.strip('/') else '/'
    for t in TOPICS:
        want = t.name if t.name.startswith('/') else prefix + t.name
        if want in names:
            out[t.name] = want
    return out


def _params(custom: dict[str, str], params_file: str | None) -> tuple[dict[str, Any], str]:
    """The run's parameters: ``params_file``, else the YAML stored in the bag, else the
    defaults; then the run's own overrides (``eha run --set``/``--case``/``--seed``/
    ``--delay``), which the recorder stores beside the file (``eha.overrides``)."""
    values, source = _params_file(custom, params_file)
    stored = custom.get('eha.overrides', '')
    applied = []
    for text in (t for t in stored.split(';') if t):
        try:
            parse_override(text, values, node_local=True)
            applied.append(text)
        except ParamError as exc:  # a bag from another version: report, do not fail
            source += f'; override {text!r} not applied ({exc})'
    if applied:
        source += ' + the run\'s overrides ' + ', '.join(applied)
    return values, source


def _params_file(custom: dict[str, str], params_file: str | None
                 ) -> tuple[dict[str, Any], str]:
    if params_file:
        return load_params(params_file), params_file
    text = custom.get('eha.params_yaml')
    if text:
        with tempfile.NamedTemporaryFile('w', suffix='.yaml', delete=False) as f:
            f.write(text)
        stored = f"bag custom_data ({custom.get('eha.params_file', '')})"
        foreign: list[str] = []  # the run's nodes ran with them (warned): not the report's job
        try:
            values = load_params(f.name, foreign=foreign)
        except ParamError as exc:  # name the bag's copy, not the temporary file
            msg = str(exc).replace(f.name, f'the params file stored in the bag, {stored}')
            raise ParamError(msg) from None
        finally:
            Path(f.name).unlink(missing_ok=True)
        if foreign:
            stored += f'; {len(foreign)} section(s) for no node of eha_joint ignored'
        return values, stored
    return load_params(None), 'package defaults (the bag stores no params)'


def _custom_data(path: Path) -> dict[str, str]:
    meta = path / 'metadata.yaml'
    if not meta.is_file():
        return {}
    try:
        import yaml

        info = yaml.safe_load(meta.read_text())['rosbag2_bagfile_information']
        return {str(k): str(v) for k, v in (info.get('custom_data') or {}).items()}
    except Exception:  # noqa: BLE001 - a damaged metadata.yaml only costs the params
        return {}


def load_run(path: str | Path, *, params_file: str | None = None,
             ns: str | None = None) -> RunData:
    """Read the bag and join its samples; ``facts`` holds counts, gaps, rates, latencies."""
    from rosbags.typesys import Stores, get_typestore

    from eha_control.bag.scan import bag_topics, open_messages
    from eha_msgs_py import contract as C

    path = Path(path)
    custom = _custom_data(path) if path.is_dir() else {}
    params, params_source = _params(custom, params_file)
    joint = params['eha_sim']['joint_name']
    store = get_typestore(Stores.ROS2_JAZZY)

    listing = bag_topics(path)
    types = {k: v[0] for k, v in listing.items()}
    counts = {k: v[1] for k, v in sorted(listing.items())}
    topic_of = match_topics(list(types), ns)
    if types and not topic_of:
        shown = sorted(types)
        more = f' and {len(shown) - 5} more' if len(shown) > 5 else ''
        under = f' under namespace {ns}' if ns is not None else ''
        msg = (f'not a bag of the eha_joint contract: {path} holds none of its topics{under} '
               f'(it holds {", ".join(shown[:5])}{more})')
        raise BagError(msg)
    # decode only what the report needs (the reference preview only as a fallback for x1d)
    needed = [C.JOINT_STATES, C.VALVE_COMMAND, C.CONTROLLER_STATE, C.GROUND_TRUTH]
    if C.CONTROLLER_STATE.name not in topic_of:
        needed.append(C.REFERENCE)
    keep = [topic_of[t.name] for t in needed if t.name in topic_of]
    it, how = open_messages(path, topics=keep)
    raw: dict[str, list[tuple[int, bytes]]] = {}
    for topic, _msgtype, t, data in it:
        raw.setdefault(topic, []).append((t, data))
    invalid = 0
    diverged = False

    def msgs(contract_name: str) -> list[tuple[int, Any]]:
        nonlocal invalid
        name = topic_of.get(contract_name)
        out = []
        for t, data in raw.get(name, []) if name else []:
            try:
                out.append((t, store.deserialize_cdr(data, types[name])))
            except Exception:  # noqa: BLE001 - a corrupt message is counted, not fatal
                invalid += 1
        return out

    def check(err: Exception) -> None:
        nonlocal invalid, diverged
        invalid += 1
        if 'non-finite' in str(err):
            diverged = True

    # joint_states: stamp -> (first receive time, x1 measured)
    state: dict[int, tuple[int, float]] = {}
    duplicates = 0
    for rx, m in msgs(C.JOINT_STATES.name):
        if joint not in list(m.name) and len(m.name):
            joint = str(m.name[0])  # a driver with another joint name: use its first joint
        try:
            stamp, x1, _x2, _f = C.read_state(m, joint)
        except C.ContractError as err:
            check(err)
            continue
        if stamp in state:
            duplicates += 1
            continue
        state[stamp] = (rx, float(x1))
    cmd: dict[int, tuple[int, float]] = {}
    for rx, m in msgs(C.VALVE_COMMAND.name):
        try:
            stamp, u = C.read_command(m, joint)
        except C.ContractError as err:
            check(err)
            continue
        cmd.setdefault(stamp, (rx, float(u)))
    sig: dict[int, dict[str, float]] = {}
    for _rx, m in msgs(C.CONTROLLER_STATE.name):
        stamp, values = C.read_signals(m)
        sig.setdefault(stamp, {k: float(v) for k, v in values.items()})
    truth: dict[int, dict[str, float]] = {}
    for _rx, m in msgs(C.GROUND_TRUTH.name):
        stamp, values = C.read_signals(m)
        truth.setdefault(stamp, {k: float(v) for k, v in values.items()})
    ref: dict[int, float] = {}
    if not sig and C.REFERENCE.name in topic_of:  # x1d from the reference preview instead
        for _rx, m in msgs(C.REFERENCE.name):
            try:
                pts = C.read_reference(m, joint)
            except C.ContractError as err:
                check(err)
                continue
            if pts:
                ref.setdefault(pts[0][0], pts[0][1][0])

    stamps = np.array(sorted(state), dtype=np.int64)
    rate_param = float(params['eha_controller']['rate_hz'])
    dt_ns = int(round(1e9 / rate_param))
    if len(stamps) > 1:
        d = np.diff(stamps)
        dt_ns = int(np.median(d))
    sim_time = bool(len(stamps) and stamps[0] < _SIM_TIME_MAX_NS)
    t0 = 0 if sim_time else (int(stamps[0]) if len(stamps) else 0)

    # gaps: samples missing from the stamp sequence, samples with no command, late commands
    missing = 0
    largest_gap = 0.0
    if len(stamps) > 1 and dt_ns > 0:
        d = np.diff(stamps)
        holes = d[d > 1.5 * dt_ns]
        missing = int(np.sum(np.round(holes / dt_ns) - 1))
        largest_gap = float(d.max()) * 1e-9
    no_cmd = [s for s in stamps if s not in cmd]
    lat_state_cmd = [(cmd[s][0] - state[s][0]) * 1e-9 for s in stamps if s in cmd]
    lat_stamp_cmd = None if sim_time else [(rx - s) * 1e-9 for s, (rx, _) in cmd.items()]
    # a command has command_delay periods to arrive; in lockstep the sim waits for every
    # command: being slower than that is not late
    deadline_s = int(params['eha_sim']['command_delay']) * dt_ns * 1e-9
    late = None if sim_time else sum(1 for v in lat_state_cmd if v > deadline_s)
    rx_times = [state[s][0] for s in stamps]
    wall_span = (max(rx_times) - min(rx_times)) * 1e-9 if rx_times else 0.0
    stamp_span = float(stamps[-1] - stamps[0]) * 1e-9 if len(stamps) > 1 else 0.0

    # the joined series: samples that have x1, x1d and u
    has_truth = bool(truth)
    keep = []
    for s in stamps:
        s = int(s)
        x1d = sig[s].get('x1d') if s in sig else ref.get(s)
        u = cmd[s][1] if s in cmd else (sig[s].get('u') if s in sig else None)
        if x1d is None or u is None:
            continue
        x1 = truth[s]['x1'] if has_truth and s in truth and 'x1' in truth[s] else (
            None if has_truth else state[s][1])
        if x1 is None:
            continue
        keep.append((s, x1, x1d, u))
    arr = np.array([k[1:] for k in keep], dtype=float).reshape(-1, 3)
    st = np.array([k[0] for k in keep], dtype=np.int64)
    t = (st - t0) * 1e-9

    def series(src: dict[int, dict[str, float]], key: str) -> np.ndarray | None:
        if not src:
            return None
        v = np.array([src.get(int(s), {}).get(key, np.nan) for s in st], dtype=float)
        return None if not v.size or np.all(np.isnan(v)) else v

    run = RunData(
        t=t, x1=arr[:, 0], x1d=arr[:, 1], u=arr[:, 2],
        mL=series(truth, 'mL'), tau=series(truth, 'tau_L'),
        mL_hat=series(sig, 'mL_hat'), tau_hat=series(sig, 'tau_L_hat'),
        x1_source=('sim/ground_truth (noise-free)' if has_truth
                   else 'joint_states (measured)'),
    )
    if not has_truth:  # hardware: no ground truth, so panels (d) and (e) are left out
        run.mL_hat = run.tau_hat = None
        run.facts['estimates_without_truth'] = bool(sig)
    mode = ('lockstep (simulated time)' if sim_time else 'realtime') if has_truth else (
        'hardware (no sim/ground_truth)')
    run.facts.update({
        'bag': str(path),
        'read_with': how['reader'],
        'bag_intact': bool(how['intact']),
        'bag_warning': how.get('warning'),
        'mode': mode,
        'joint': joint,
        'params_source': params_source,
        'params': params,
        'topics': {t: {'type': types[t], 'count': n} for t, n in counts.items()},
        'message_counts': counts,
        'contract_topics_found': topic_of,
        'invalid_messages': invalid,
        'diverged': diverged,
        'samples_in_bag': len(stamps),
        'samples_used': len(st),
        'gaps': {
            'sample_period_s': dt_ns * 1e-9,
            'missing_samples': missing,
            'largest_gap_s': largest_gap,
            'duplicate_samples': duplicates,
            'samples_without_command': len(no_cmd),
            'late_commands': late,
            'late_threshold_s': None if sim_time else deadline_s,
        },
        'loop_rate_hz': (len(stamps) - 1) / stamp_span if stamp_span > 0 else None,
        'nominal_rate_hz': rate_param,
        'received_rate_hz': (len(stamps) - 1) / wall_span if wall_span > 0 else None,
        'realtime_factor': stamp_span / wall_span if wall_span > 0 else None,
        'latency_stamp_to_command_s': _pct(lat_stamp_cmd) if lat_stamp_cmd is not None
        else None,
        'latency_state_to_command_s': _pct(lat_state_cmd),
        'stamp_clock': 'simulated' if sim_time else 'ROS/system time',
    })
    return run
