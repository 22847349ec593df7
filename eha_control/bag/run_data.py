"""A recorded run read back: per-sample arrays straight from the bag's CDR bytes (no rclpy).

Four steps, each a function of its own:

1. **decode** (``decode``): every message of the contract topics the report needs goes through
   the contract's CDR reader for its topic (``DECODERS``: ``eha_msgs_py.cdr``), straight from
   the raw bytes, never through Python message objects; a message its reader refuses is
   counted (``invalid_messages``), never used.  Series topics give one row per sample.
2. **time base** (``time_base``): the sample grid.  The period is ``eha_sim.rate_hz`` of the
   run's parameters (checked against the stamps); sample 0 is at t = 0 in lockstep (simulated
   time starts at 0) and at the earliest sample stamp in the bag in realtime.  Its length is
   the plant's published count when the bag knows it (the plant's final ``/diagnostics``
   status, ``samples_published``), else up to the newest sample in the bag.
3. **gaps** (``gaps``): per series topic, which grid samples the bag holds; the missing ones
   by topic and as intervals (for the figure), duplicates; ``bag_complete``.  In realtime a
   loss before the earliest sample of every topic shows as missing at the end (the grid
   starts at the earliest sample the bag holds); the count is right either way.
4. **join** (``join``): the per-sample arrays on the grid, NaN where the bag lacks a sample;
   the metrics use the complete samples (x1, x1d and u all present), the figure the grid.

x1 is the noise-free ``sim/ground_truth`` position when the bag has it (as ``eha sim`` uses
the true state), else the measured ``joint_state_series`` position; u is the current the
plant applied (``applied_current``), else the controller's plan (``controller_state``).

Latencies are realtime only (simulated-time stamps are not on the recorder's clock):
``latency_stamp_to_command_s``, a ``valve_command``'s receive time minus the stamp of the
sample it answers, and ``recorder_lag_s``, each series message's receive time minus the stamp
of its newest sample (the recorder's lag behind the plant; target p99 <= 50 ms, issue 12).
``latency_state_to_command_s`` (command receive time minus the receive time of the
``joint_state_series`` message it answers, both on the recorder's clock) holds in every mode.
"""

from __future__ import annotations

import json
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from eha_control.bag.errors import BagError
from eha_control.bag.ledger import SIM_TIME_MAX_NS
from eha_control.params import ParamError, load_params, parse_override

__all__ = ['DECODERS', 'Decoded', 'Grid', 'LAG_TARGET_S', 'RunData', 'Series', 'decode',
           'gaps', 'join', 'load_run', 'match_topics', 'plant_count', 'plant_status',
           'time_base']

#: issue 12's target for the recorder's lag, p99 [s]
LAG_TARGET_S = 0.05
#: the plant node's names (the UDP driver runs as eha_sim under eha run)
_PLANT_NODES = ('eha_sim', 'eha_driver')


# --------------------------------------------------------------------------- 1. decode
def _state_rows(data: bytes, joint: str) -> tuple[tuple[str, ...], list[tuple[int, tuple]]]:
    from eha_msgs_py.cdr import read_state_series_cdr

    return ('x1', 'x2', 'force'), [(s, (x1, x2, f))
                                   for s, x1, x2, f in read_state_series_cdr(data, joint)]


def _signal_rows(what: str) -> Callable[[bytes, str], Any]:
    def rows(data: bytes, _joint: str) -> tuple[tuple[str, ...], list[tuple[int, tuple]]]:
        from eha_msgs_py.cdr import read_signal_series_cdr

        names, points = read_signal_series_cdr(data, what)
        if not points:
            from eha_msgs_py.errors import ContractError

            msg = f'{what}: no points'
            raise ContractError(msg)
        return tuple(names), points

    return rows


def _horizon(data: bytes, joint: str) -> Any:
    from eha_msgs_py.cdr import read_horizon_cdr

    return read_horizon_cdr(data, joint)


def _reference(data: bytes, joint: str) -> Any:
    from eha_msgs_py.cdr import read_reference_cdr

    return read_reference_cdr(data, joint)


def _diagnostics(data: bytes, _joint: str) -> Any:
    from eha_msgs_py.cdr import read_diagnostics_cdr

    return read_diagnostics_cdr(data)


#: contract topic -> its reader: series topics give (column names, [(stamp_ns, values)])
DECODERS: dict[str, Callable[[bytes, str], Any]] = {
    'joint_state_series': _state_rows,
    'applied_current': _signal_rows('applied_current'),
    'controller_state': _signal_rows('controller_state'),
    'sim/ground_truth': _signal_rows('sim/ground_truth'),
    'valve_command': _horizon,
    'reference': _reference,
    '/diagnostics': _diagnostics,
}


@dataclass
class Series:
    """One series topic: its distinct samples in stamp order, and its messages."""

    names: tuple[str, ...]  #: the columns of ``values``
    stamps: np.ndarray  #: int64 [ns], sorted, distinct
    values: np.ndarray  #: (samples, columns)
    messages: int = 0
    duplicates: int = 0
    rx_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  #: per message
    newest_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  #: per msg
    max_points: int = 0

    def column(self, name: str) -> np.ndarray | None:
        return self.values[:, self.names.index(name)] if name in self.names else None


@dataclass
class Decoded:
    """Everything ``decode`` read from the bag."""

    series: dict[str, Series]
    commands: list[tuple[int, int, int]]  #: (rx_ns, answered stamp_ns, first sample stamp)
    reference: dict[int, float]  #: stamp -> x1d (the previews' points)
    diagnostics: list[tuple[int, int, str, str, dict[str, str]]]  #: (rx, level, name, hw, kv)
    joint: str
    invalid: dict[str, int]
    diverged: bool = False


def _series(rows: list[tuple[int, tuple]], names: tuple[str, ...], per_msg: list[tuple]
            ) -> Series:
    if not rows:
        return Series(names, np.zeros(0, np.int64), np.zeros((0, len(names))))
    stamps = np.fromiter((r[0] for r in rows), np.int64, len(rows))
    values = np.array([r[1] for r in rows], dtype=float).reshape(len(rows), len(names))
    uniq, first = np.unique(stamps, return_index=True)  # the first copy of each sample
    rx = np.array([m[0] for m in per_msg], np.int64)
    newest = np.array([m[1] for m in per_msg], np.int64)
    return Series(names, uniq, values[first], len(per_msg), len(stamps) - len(uniq), rx,
                  newest, max(m[2] for m in per_msg))


def _decode_series(name: str, msgs: list[tuple[int, bytes]], joint: str,
                   invalid: dict[str, int]) -> tuple[Series, bool]:
    """(the topic as a ``Series``, whether a refused message was non-finite)."""
    from eha_msgs_py.errors import ContractError

    reader = DECODERS[name]
    rows: list[tuple[int, tuple]] = []
    per_msg: list[tuple[int, int, int]] = []
    names: tuple[str, ...] | None = None
    diverged = False
    for rx, data in msgs:
        try:
            cols, points = reader(data, joint)
            if names is not None and cols != names:
                msg = f'{name}: signals {list(cols)}, earlier messages {list(names)}'
                raise ContractError(msg)
        except Exception as exc:  # noqa: BLE001 - ContractError or a reader's own failure
            invalid[name] = invalid.get(name, 0) + 1
            diverged = diverged or 'non-finite' in str(exc)
            continue
        names = cols
        rows += points
        per_msg.append((rx, points[-1][0], len(points)))
    return _series(rows, names or (), per_msg), diverged


def _series_joint(msgs: list[tuple[int, bytes]], joint: str) -> str:
    """The joint of the state series: ``joint`` if its first message names it, else the
    first joint it names (a driver with another joint name)."""
    from eha_msgs_py.cdr import read_trajectory_cdr

    for _rx, data in msgs[:1]:
        try:
            names = read_trajectory_cdr(data)[2]
        except Exception:  # noqa: BLE001 - the decoder counts it
            return joint
        if names and joint not in names:
            return str(names[0])
    return joint


def decode(raw: dict[str, list[tuple[int, bytes]]], joint: str) -> Decoded:
    """Step 1: every message of ``raw`` (contract topic -> [(receive time, CDR bytes)])."""
    from eha_msgs_py.contract import SERIES_TOPICS

    invalid: dict[str, int] = {}
    joint = _series_joint(raw.get('joint_state_series', []), joint)
    out = Decoded({}, [], {}, [], joint, invalid)
    for name in SERIES_TOPICS:
        if name in raw:
            out.series[name], div = _decode_series(name, raw[name], joint, invalid)
            out.diverged = out.diverged or div

    def each(name: str) -> Any:
        for rx, data in raw.get(name, []):
            try:
                yield rx, DECODERS[name](data, joint)
            except Exception as exc:  # noqa: BLE001 - counted, never used
                invalid[name] = invalid.get(name, 0) + 1
                out.diverged = out.diverged or 'non-finite' in str(exc)

    out.commands = [(rx, answered, pts[0][0]) for rx, (answered, _s, pts) in each(
        'valve_command')]
    for _rx, pts in each('reference'):
        for t, vals in pts:
            out.reference.setdefault(t, vals[0])
    out.diagnostics = [(rx, lvl, name, hw, kv) for rx, (_st, statuses) in each('/diagnostics')
                       for lvl, name, _m, hw, kv in statuses]
    return out


# ------------------------------------------------------------------------ 2. time base
@dataclass
class Grid:
    """The sample grid (step 2) and the per-sample arrays on it (step 4; NaN = missing)."""

    origin_ns: int
    dt_ns: int
    n: int  #: samples on the grid
    sim_time: bool
    expected: int | None  #: the plant's published count, if the bag knows it
    expected_source: str
    period_source: str
    t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    present: dict[str, np.ndarray] = field(default_factory=dict)  #: topic -> bool per sample
    missing_intervals: list[tuple[float, float]] = field(default_factory=list)  #: [s]

    def index(self, stamps: np.ndarray) -> np.ndarray:
        return (stamps - self.origin_ns) // self.dt_ns


def plant_status(diags: list[tuple[int, int, str, str, dict[str, str]]]
                 ) -> dict[str, str] | None:
    """The plant's newest ``/diagnostics`` values in the bag (its final one if there)."""
    best: tuple[bool, int, dict[str, str]] | None = None
    for rx, _lvl, _name, hw, kv in diags:
        if hw in _PLANT_NODES and 'samples_published' in kv:
            key = (kv.get('done') == 'True', rx, kv)
            if best is None or key[:2] >= best[:2]:
                best = key
    return None if best is None else best[2]


def plant_count(diags: list[tuple[int, int, str, str, dict[str, str]]]
                ) -> tuple[int | None, str]:
    """How many samples the plant published, from its newest ``/diagnostics`` status in the
    bag (``last_sample`` + 1, else ``samples_published``), and where it came from (final:
    the run's end; else a lower bound)."""
    kv = plant_status(diags)
    best = None
    if kv is not None:
        # samples 0..last_sample: what the plant published, each sample once (its
        # samples_published also counts the lockstep handshake's re-published message)
        last = kv.get('last_sample', '')
        n = int(last) + 1 if last.isdigit() else (
            int(kv['samples_published']) if kv['samples_published'].isdigit() else None)
        best = None if n is None else (0, n, kv.get('done') == 'True')
    if best is None:
        return None, ('unknown (no plant /diagnostics in the bag): the grid ends at the newest '
                      'sample')
    if best[2]:
        return best[1], 'the plant\'s final /diagnostics (its samples at the end of the run)'
    return best[1], ('the plant\'s last /diagnostics before the bag ends (the run did not '
                     'finish in the bag: a lower bound)')


def time_base(dec: Decoded, rate_hz: float) -> Grid:
    """Step 2: the grid from the params' rate, the stamps and the plant's count."""
    dt = int(round(1e9 / rate_hz))
    source = f'eha_sim.rate_hz = {rate_hz:g} Hz'
    ref = dec.series.get('joint_state_series')
    if ref is not None and len(ref.stamps) > 2:
        seen = int(np.median(np.diff(ref.stamps)))
        if abs(seen - dt) > 0.01 * dt:
            source = (f'the stamps ({seen} ns; eha_sim.rate_hz = {rate_hz:g} Hz disagrees: '
                      'the bag is of another configuration)')
            dt = seen
    firsts = [int(s.stamps[0]) for s in dec.series.values() if len(s.stamps)]
    lasts = [int(s.stamps[-1]) for s in dec.series.values() if len(s.stamps)]
    sim_time = bool(firsts) and min(firsts) < SIM_TIME_MAX_NS
    origin = 0 if sim_time or not firsts else min(firsts)
    expected, exp_source = plant_count(dec.diagnostics)
    seen_n = (max(lasts) - origin) // dt + 1 if lasts else 0
    final = expected is not None and 'final' in exp_source
    n = max(seen_n, expected or 0)
    return Grid(origin, dt, n, sim_time, expected if final else None, exp_source, source)


# ----------------------------------------------------------------------------- 3. gaps
def _runs(missing: np.ndarray) -> list[tuple[int, int]]:
    """[(first, last)] sample index of each run of True."""
    if not missing.any():
        return []
    d = np.diff(np.concatenate(([0], missing.astype(np.int8), [0])))
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1
    return list(zip(starts.tolist(), ends.tolist()))


def gaps(dec: Decoded, grid: Grid) -> dict[str, Any]:
    """Step 3: per series topic, the grid samples it holds and lacks; the loss by topic."""
    from eha_msgs_py.contract import SERIES_TOPICS

    wanted = [n for n in SERIES_TOPICS if n in dec.series
              or n in ('joint_state_series', 'applied_current')]
    per: dict[str, dict[str, Any]] = {}
    union = np.zeros(grid.n, bool)
    off_grid = 0
    for name in wanted:
        s = dec.series.get(name)
        present = np.zeros(grid.n, bool)
        if s is not None and len(s.stamps):
            k = grid.index(s.stamps)
            on = ((s.stamps - grid.origin_ns) % grid.dt_ns == 0) & (k >= 0) & (k < grid.n)
            off_grid += int((~on).sum())
            present[k[on]] = True
        grid.present[name] = present
        runs = _runs(~present)
        union |= ~present
        per[name] = {'messages': s.messages if s else 0, 'expected': grid.n,
                     'present': int(present.sum()), 'missing': int((~present).sum()),
                     'duplicates': s.duplicates if s else 0, 'gaps': len(runs),
                     'largest_gap_s': max((b - a + 1 for a, b in runs), default=0)
                     * grid.dt_ns * 1e-9}
    half = 0.5 * grid.dt_ns * 1e-9
    t = lambda k: k * grid.dt_ns * 1e-9  # noqa: E731
    grid.missing_intervals = [(t(a) - half, t(b) + half) for a, b in _runs(union)]
    missing = {n: p['missing'] for n, p in per.items()}
    complete = (None if grid.expected is None and not any(missing.values())
                else grid.expected is not None and not any(missing.values()))
    return {'series': per, 'missing_by_topic': missing, 'bag_complete': complete,
            'samples_missing_any_topic': int(union.sum()), 'off_grid_samples': off_grid,
            'samples_expected': grid.expected, 'samples_expected_source': grid.expected_source,
            'samples_on_grid': grid.n}


# ----------------------------------------------------------------------------- 4. join
def _on_grid(grid: Grid, s: Series | None, column: str) -> np.ndarray | None:
    """``s``'s column on the grid (NaN where the sample is missing), None without it."""
    if s is None or column not in s.names or not len(s.stamps):
        return None
    out = np.full(grid.n, np.nan)
    k = grid.index(s.stamps)
    on = ((s.stamps - grid.origin_ns) % grid.dt_ns == 0) & (k >= 0) & (k < grid.n)
    out[k[on]] = s.column(column)[on]
    return out


def join(dec: Decoded, grid: Grid) -> tuple[str, str]:
    """Step 4: ``grid.arrays`` (x1, x1d, u, mL, mL_hat, tau, tau_hat on the grid); returns
    where x1 and u came from."""
    grid.t = np.arange(grid.n) * (grid.dt_ns * 1e-9)
    truth = dec.series.get('sim/ground_truth')
    ctl = dec.series.get('controller_state')
    x1 = _on_grid(grid, truth, 'x1')
    x1_source = 'sim/ground_truth (noise-free)'
    if x1 is None:
        x1 = _on_grid(grid, dec.series.get('joint_state_series'), 'x1')
        x1_source = 'joint_state_series (measured)'
    u = _on_grid(grid, dec.series.get('applied_current'), 'current')
    u_source = 'applied_current (the current the plant applied)'
    if u is None:
        u = _on_grid(grid, ctl, 'u')
        u_source = 'controller_state u (the current planned; no applied_current in the bag)'
    x1d = _on_grid(grid, ctl, 'x1d')
    if x1d is None and dec.reference:  # the reference previews' points instead
        x1d = np.full(grid.n, np.nan)
        for t, v in dec.reference.items():
            k, rem = divmod(t - grid.origin_ns, grid.dt_ns)
            if not rem and 0 <= k < grid.n:
                x1d[k] = v
    nan = np.full(grid.n, np.nan)
    grid.arrays = {'x1': nan if x1 is None else x1, 'x1d': nan if x1d is None else x1d,
                   'u': nan if u is None else u}
    for key, s, col in (('mL', truth, 'mL'), ('tau', truth, 'tau_L'),
                        ('mL_hat', ctl, 'mL_hat'), ('tau_hat', ctl, 'tau_L_hat')):
        a = _on_grid(grid, s, col)
        if a is not None and not np.all(np.isnan(a)):
            grid.arrays[key] = a
    return x1_source, u_source


# ------------------------------------------------------------------ latencies, sources
def _pct(values: Sequence[float] | np.ndarray) -> dict[str, float] | None:
    if not len(values):
        return None
    a = np.asarray(values, dtype=float)
    p = np.percentile(a, [50, 90, 99])
    return {'p50': float(p[0]), 'p90': float(p[1]), 'p99': float(p[2]), 'max': float(a.max()),
            'n': len(a)}


def recorder_lag(dec: Decoded, grid: Grid) -> dict[str, Any]:
    """The recorder's lag: receive time minus the newest sample's stamp of each series
    message, all topics and by topic [s]; null in lockstep (simulated-time stamps)."""
    if grid.sim_time or not dec.series:
        return {'recorder_lag_s': None, 'recorder_lag_by_topic_s': None,
                'recorder_lag_target_s': LAG_TARGET_S, 'recorder_lag_ok': None}
    lags = {n: (s.rx_ns - s.newest_ns) * 1e-9 for n, s in dec.series.items() if s.messages}
    every = np.concatenate(list(lags.values())) if lags else np.zeros(0)
    total = _pct(every)
    return {'recorder_lag_s': total,
            'recorder_lag_by_topic_s': {n: _pct(v) for n, v in sorted(lags.items())},
            'recorder_lag_target_s': LAG_TARGET_S,
            'recorder_lag_ok': None if total is None else total['p99'] <= LAG_TARGET_S}


def sources(dec: Decoded) -> dict[str, int] | None:
    """Samples in the bag by where their current came from (``applied_current``'s source)."""
    from eha_msgs_py.contract import SOURCE_CODES

    s = dec.series.get('applied_current')
    src = s.column('source') if s is not None else None
    if src is None:
        return None
    codes = np.rint(src).astype(int)
    out = {name: int(np.sum(codes == i)) for i, name in enumerate(SOURCE_CODES)}
    other = int(len(codes) - sum(out.values()))
    if other:
        out['unknown_code'] = other
    return out


def command_latency(dec: Decoded, grid: Grid, delay: int) -> dict[str, Any]:
    """Command latencies and late commands (see the module doc)."""
    state = dec.series.get('joint_state_series')
    rx_of: dict[int, int] = {}
    if state is not None:
        for rx, newest in zip(state.rx_ns.tolist(), state.newest_ns.tolist()):
            rx_of.setdefault(newest, rx)
    first: dict[int, int] = {}
    for rx, answered, _f in dec.commands:
        first.setdefault(answered, rx)  # (a repeated answer to a re-published message)
    deadline_s = delay * grid.dt_ns * 1e-9
    stamp_cmd = None if grid.sim_time else [(rx - a) * 1e-9 for a, rx in first.items()]
    state_cmd = [(rx - rx_of[a]) * 1e-9 for a, rx in first.items() if a in rx_of]
    return {
        'latency_stamp_to_command_s': None if stamp_cmd is None else _pct(stamp_cmd),
        'latency_state_to_command_s': _pct(state_cmd),
        'commands': len(first),
        'late_commands': None if stamp_cmd is None else sum(v > deadline_s for v in stamp_cmd),
        'late_threshold_s': None if grid.sim_time else deadline_s,
    }


# ------------------------------------------------------------------------- the run
@dataclass
class RunData:
    """The run: complete samples (x1, x1d, u all present) for the metrics, ``grid`` (every
    sample, NaN where the bag lacks it) for the figure, and the facts of the bag."""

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
    grid: Grid | None = None


def match_topics(names: Sequence[str], ns: str | None) -> dict[str, str]:
    """contract topic name -> bag topic name (relative ones under one namespace)."""
    from eha_msgs_py.contract import JOINT_STATE_SERIES, TOPICS

    out: dict[str, str] = {}
    anchor = '/' + JOINT_STATE_SERIES.name
    if ns is None:
        roots = sorted({n[: -len(anchor) + 1] for n in names if n.endswith(anchor)})
        if len(roots) > 1:
            msg = (f'the bag holds {JOINT_STATE_SERIES.name} in several namespaces '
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


def _read_raw(path: Path, ns: str | None) -> tuple[dict[str, list[tuple[int, bytes]]],
                                                   dict[str, Any]]:
    """The bag's messages of the topics ``DECODERS`` reads, by contract topic, and how the
    bag was read (its topics, counts, reader)."""
    from eha_control.bag.scan import bag_topics, open_messages

    listing = bag_topics(path)
    types = {k: v[0] for k, v in listing.items()}
    topic_of = match_topics(list(types), ns)
    if types and not topic_of:
        shown = sorted(types)
        more = f' and {len(shown) - 5} more' if len(shown) > 5 else ''
        under = f' under namespace {ns}' if ns is not None else ''
        msg = (f'not a bag of the eha_joint contract: {path} holds none of its topics{under} '
               f'(it holds {", ".join(shown[:5])}{more})')
        raise BagError(msg)
    contract_of = {bag: name for name, bag in topic_of.items() if name in DECODERS}
    it, how = open_messages(path, topics=list(contract_of))
    raw: dict[str, list[tuple[int, bytes]]] = {}
    for topic, _msgtype, t, data in it:
        raw.setdefault(contract_of[topic], []).append((t, data))
    how.update({'types': types, 'counts': {k: v[1] for k, v in sorted(listing.items())},
                'topic_of': topic_of})
    return raw, how


def _recorder_summary(custom: dict[str, str], dec: Decoded) -> dict[str, Any] | None:
    """What the recorder itself counted: the bag's ``eha.recorder_summary`` (written on a
    clean close), else its newest ``/diagnostics`` status in the bag (a SIGKILL'd one)."""
    text = custom.get('eha.recorder_summary')
    if text:
        try:
            out = json.loads(text)
            out['from'] = 'bag custom_data eha.recorder_summary'
            return dict(out)
        except ValueError:
            pass
    mine = [(rx, kv) for rx, _lvl, _n, hw, kv in dec.diagnostics if hw == 'eha_recorder']
    if not mine:
        return None
    out = dict(max(mine, key=lambda m: m[0])[1])
    out['from'] = 'the recorder\'s newest /diagnostics in the bag (it did not close the bag)'
    return out


def _plant_facts(dec: Decoded) -> dict[str, Any]:
    """The plant's own figures from its newest ``/diagnostics`` in the bag (numbers parsed;
    {} without one): samples published, by source, watchdog trips, stroke contacts."""
    kv = plant_status(dec.diagnostics) or {}
    out: dict[str, Any] = {}
    for key in ('samples_published', 'samples_fresh', 'samples_buffered', 'samples_uncovered',
                'samples_idle', 'samples_safe', 'watchdog_trips', 'stroke_contacts',
                'commands_received', 'late_commands', 'done'):
        text = kv.get(key)
        if text is None or text == 'None':
            continue
        out[key] = text == 'True' if key == 'done' else (int(text) if text.lstrip(
            '-').isdigit() else text)
    return out


def _rates(dec: Decoded, grid: Grid) -> dict[str, Any]:
    s = dec.series.get('joint_state_series')
    n = len(s.stamps) if s is not None else 0
    span = float(s.stamps[-1] - s.stamps[0]) * 1e-9 if n > 1 else 0.0
    wall = float(s.rx_ns.max() - s.rx_ns.min()) * 1e-9 if s is not None and s.messages > 1 \
        else 0.0
    return {'samples_in_bag': n, 'loop_rate_hz': (n - 1) / span if span > 0 else None,
            'received_rate_hz': (n - 1) / wall if wall > 0 else None,
            'realtime_factor': span / wall if wall > 0 else None,
            'samples_per_message_seen': s.max_points if s is not None else None}


def load_run(path: str | Path, *, params_file: str | None = None,
             ns: str | None = None) -> RunData:
    """Read the bag: decode, time base, gaps, join; ``facts`` holds counts, loss by topic,
    sources, latencies, the recorder's lag and how the bag was read."""
    path = Path(path)
    custom = _custom_data(path) if path.is_dir() else {}
    params, params_source = _params(custom, params_file)
    raw, how = _read_raw(path, ns)
    dec = decode(raw, params['eha_sim']['joint_name'])
    grid = time_base(dec, float(params['eha_sim']['rate_hz']))
    loss = gaps(dec, grid)
    x1_source, u_source = join(dec, grid)
    a = grid.arrays
    ok = np.isfinite(a['x1']) & np.isfinite(a['x1d']) & np.isfinite(a['u'])
    has_truth = 'sim/ground_truth' in dec.series
    pick = {k: v[ok] for k, v in a.items()}
    run = RunData(t=grid.t[ok], x1=a['x1'][ok], x1d=a['x1d'][ok], u=a['u'][ok],
                  mL=pick.get('mL'), tau=pick.get('tau'), mL_hat=pick.get('mL_hat'),
                  tau_hat=pick.get('tau_hat'), x1_source=x1_source, grid=grid)
    if not has_truth:  # hardware: no ground truth, so panels (d) and (e) are left out
        run.facts['estimates_without_truth'] = 'mL_hat' in a
        run.mL_hat = run.tau_hat = None
        a.pop('mL_hat', None)
        a.pop('tau_hat', None)
    mode = ('lockstep (simulated time)' if grid.sim_time else 'realtime') if has_truth else (
        'hardware (no sim/ground_truth)')
    run.facts.update(_facts(path, how, dec, grid, loss, params, params_source, mode, u_source))
    run.facts['recorder'] = _recorder_summary(custom, dec)
    run.facts['plant'] = _plant_facts(dec)
    run.facts['stroke_contacts'] = run.facts['plant'].get('stroke_contacts')
    run.facts['samples_used'] = int(ok.sum())
    return run


def _facts(path: Path, how: dict[str, Any], dec: Decoded, grid: Grid, loss: dict[str, Any],
           params: dict[str, Any], params_source: str, mode: str, u_source: str
           ) -> dict[str, Any]:
    series = loss['series']
    largest = max((p['largest_gap_s'] for p in series.values()), default=0.0)
    lat = command_latency(dec, grid, int(params['eha_sim']['command_delay']))
    out = {
        'bag': str(path), 'read_with': how['reader'], 'bag_intact': bool(how['intact']),
        'bag_warning': how.get('warning'), 'mode': mode, 'joint': dec.joint,
        'params_source': params_source, 'params': params, 'u_source': u_source,
        'topics': {t: {'type': how['types'][t], 'count': n} for t, n in how['counts'].items()},
        'message_counts': how['counts'], 'contract_topics_found': how['topic_of'],
        'invalid_messages': sum(dec.invalid.values()),
        'invalid_by_topic': dict(sorted(dec.invalid.items())), 'diverged': dec.diverged,
        'sample_period_s': grid.dt_ns * 1e-9, 'sample_period_source': grid.period_source,
        'nominal_rate_hz': float(params['eha_sim']['rate_hz']),
        'samples_per_message': int(params['eha_sim']['samples_per_message']),
        'sources': sources(dec),
        'gaps': {'sample_period_s': grid.dt_ns * 1e-9,
                 'missing_samples': loss['samples_missing_any_topic'],
                 'largest_gap_s': largest,
                 'duplicate_samples': sum(p['duplicates'] for p in series.values()),
                 'late_commands': lat.pop('late_commands'),
                 'late_threshold_s': lat.pop('late_threshold_s')},
        'stamp_clock': 'simulated' if grid.sim_time else 'ROS/system time',
    }
    out.update(loss)
    out.update(lat)
    out.update(recorder_lag(dec, grid))
    out.update(_rates(dec, grid))
    return out
