"""Offline runs written as bags, as the nodes would publish them (shared by test_report.py,
test_layers.py and the ``lockstep_bag`` fixture of conftest.py).  The contract's own CDR
writers (``eha_msgs_py.cdr``) and the project's ``BagWriter``: no rclpy."""

from __future__ import annotations

from collections.abc import Collection
from pathlib import Path
from typing import Any

SERIES = ('joint_state_series', 'applied_current', 'controller_state', 'sim/ground_truth')


def _diagnostics(store: Any, stamp_ns: int, hw: str, values: dict[str, Any]) -> bytes:
    """A one-status ``DiagnosticArray`` as the nodes publish it (rosbags' serialiser)."""
    T = store.types
    st = T['diagnostic_msgs/msg/DiagnosticStatus'](
        level=0, name=f'{hw}: loop', message='done', hardware_id=hw,
        values=[T['diagnostic_msgs/msg/KeyValue'](key=k, value=str(v))
                for k, v in values.items()])
    arr = T['diagnostic_msgs/msg/DiagnosticArray'](
        header=T['std_msgs/msg/Header'](stamp=T['builtin_interfaces/msg/Time'](
            sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9), frame_id=''), status=[st])
    return bytes(store.serialize_cdr(arr, 'diagnostic_msgs/msg/DiagnosticArray'))


def write_run_bag(path: Path, res: Any, *, mode: str = 'lockstep', drop: Collection[int] = (),
                  drop_topics: Collection[str] = SERIES, late: Collection[int] = (),
                  chunk_bytes: int = 1 << 16, params_file: Path | None = None, ns: str = '',
                  latency_ns: dict[int, int] | None = None, overrides: str = '',
                  batch: int | None = None, lag_ns: dict[int, int] | None = None,
                  plant_diag: bool = True) -> Path:
    """Write ``res`` (an ``offline.SimResult``) as the nodes publish it: messages of
    ``batch`` samples (default: the run's ``samples_per_message``) on the series topics, one
    horizon per message on ``valve_command``, the plant's final ``/diagnostics``.

    ``drop``: sample indices whose *messages* are left out of ``drop_topics`` (a message
    holding one of them is lost whole, as DDS loses it).  ``late``: messages (by the index of
    their newest sample) whose command comes 3 sample periods after their newest sample
    (realtime), ``latency_ns`` other latencies; ``lag_ns``: the recorder's receive time of
    message k (index of its newest sample) minus that sample's stamp (default 0.3 ms)."""
    from rosbags.typesys import Stores, get_typestore

    from eha_control.bag import BagWriter, contract_qos
    from eha_msgs_py import cdr
    from eha_msgs_py import contract as C

    store = get_typestore(Stores.ROS2_JAZZY)
    m = batch or int(res.params['eha_sim']['samples_per_message'])
    if params_file:
        custom = {'eha.params_yaml': params_file.read_text(),
                  'eha.params_file': str(params_file)}
    else:  # the run's own values, as the recorder stores its params file
        import yaml

        custom = {'eha.params_yaml': yaml.safe_dump(
            {node: {'ros__parameters': dict(v)} for node, v in res.params.items()},
            sort_keys=True)}
    if overrides:
        custom['eha.overrides'] = overrides
    w = BagWriter(path, chunk_bytes=chunk_bytes, custom_data=custom)
    q = [contract_qos(True, 10, False)]
    traj = 'trajectory_msgs/msg/JointTrajectory'
    names = [C.JOINT_STATE_SERIES.name, C.VALVE_COMMAND.name, C.CONTROLLER_STATE.name,
             C.APPLIED_CURRENT.name] + ([C.GROUND_TRUTH.name] if mode != 'hardware' else [])
    conns = {n: w.add_topic(f'{ns}/{n}', traj, q) for n in names}
    diag = w.add_topic('/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray', q)
    clock = w.add_topic('/clock', 'rosgraph_msgs/msg/Clock', q) if mode == 'lockstep' else None
    writers = {C.JOINT_STATE_SERIES.name: cdr.StateSeriesWriter('eha_joint'),
               C.APPLIED_CURRENT.name: cdr.SignalSeriesWriter(C.APPLIED_SIGNALS),
               C.CONTROLLER_STATE.name: cdr.SignalSeriesWriter(C.CONTROLLER_SIGNALS),
               C.GROUND_TRUTH.name: cdr.SignalSeriesWriter(C.GROUND_TRUTH_SIGNALS)}
    horizon = cdr.HorizonWriter('eha_joint', 'session-1')
    dt, n = 1_000_000, len(res.t)
    epoch = 0 if mode == 'lockstep' else 1_700_000_000 * 10**9
    rx0 = 1_700_000_000 * 10**9 + 5 * 10**8
    delay = int(res.timing.delay)
    h = int(res.params['eha_controller']['horizon'])
    drop, drop_topics = set(drop), set(drop_topics)
    for k0 in range(0, n, m):
        ks = list(range(k0, min(k0 + m, n)))
        e = ks[-1]
        st, newest = epoch + k0 * dt, epoch + e * dt
        rx = rx0 + e * dt if mode == 'lockstep' else newest + (lag_ns or {}).get(e, 300_000)
        offsets = [i * dt for i in range(len(ks))]
        if clock is not None:
            w.write(clock, rx, cdr.clock_cdr(newest))
        rows = _rows(res, ks)
        lost = bool(drop & set(ks))
        for name, values in rows.items():
            if name in conns and not (lost and name in drop_topics):
                w.write(conns[name], rx + 1000, writers[name].pack(st, values, offsets))
        lat = 3 * dt if e in late else (latency_ns or {}).get(e, 200_000)
        first = min(e + delay, n - 1)
        us = [float(res.u[min(first + i, n - 1)]) for i in range(h)]
        w.write(conns[C.VALVE_COMMAND.name], rx + lat,
                horizon.pack(newest, us, [(first - e + i) * dt for i in range(h)]))
    if plant_diag:
        end = rx0 + n * dt if mode == 'lockstep' else epoch + n * dt + 10**6
        w.write(diag, end, _diagnostics(store, end, 'eha_sim', {
            'samples_published': n, 'last_sample': n - 1, 'done': True, 'samples_fresh': n,
            'stroke_contacts': res.metrics.get('stroke_contacts', 0)}))
    w.close()
    return path


def _rows(res: Any, ks: list[int]) -> dict[str, list[float]]:
    """The flat values of the series messages holding samples ``ks``."""
    a = res.params['eha_sim']['A']
    state, applied, ctl, truth = [], [], [], []
    for k in ks:
        y, x = res.y[k], res.x[k]
        state += [y[0], y[1], a * y[2]]
        applied += [float(res.u_applied[k]), float(res.source[k])]
        ctl += [y[0] - res.ref[k][0], res.ref[k][0], res.mL_hat[k], res.tau_hat[k], 0.0,
                float(res.u[k])]
        truth += [x[0], x[1], x[2], res.mL[k], res.tau[k]]
    return {'joint_state_series': state, 'applied_current': applied,
            'controller_state': ctl, 'sim/ground_truth': truth}
