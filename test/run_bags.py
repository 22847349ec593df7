"""Offline runs written as bags, as the nodes would publish them (shared by test_report.py,
test_layers.py and the ``lockstep_bag`` fixture of conftest.py).  rosbags and the project's
``BagWriter`` only: no rclpy."""

from __future__ import annotations

from pathlib import Path
from typing import Any

JS = 'sensor_msgs/msg/JointState'


def write_run_bag(path: Path, res: Any, *, mode: str = 'lockstep', drop: set[int] = frozenset(),
                  late: set[int] = frozenset(), chunk_bytes: int = 1 << 16,
                  params_file: Path | None = None, ns: str = '',
                  latency_ns: dict[int, int] | None = None, overrides: str = '') -> Path:
    """Write ``res`` (an ``offline.SimResult``) as the nodes would publish it, with the
    project's own ``BagWriter`` and rosbags' serialiser (no rclpy)."""
    import numpy as np
    from rosbags.typesys import Stores, get_typestore

    from eha_control.bag import BagWriter, contract_qos
    from eha_msgs_py import contract as C

    store = get_typestore(Stores.ROS2_JAZZY)
    T = store.types

    def stamp(ns_: int) -> Any:
        return T['builtin_interfaces/msg/Time'](sec=ns_ // 10**9, nanosec=ns_ % 10**9)

    def js(st: int, names: Any, pos: Any, vel: Any = (), eff: Any = ()) -> bytes:
        return store.serialize_cdr(T[JS](
            header=T['std_msgs/msg/Header'](stamp=stamp(st), frame_id=''), name=list(names),
            position=np.array(pos, dtype=float), velocity=np.array(vel, dtype=float),
            effort=np.array(eff, dtype=float)), JS)

    custom = {'eha.params_yaml': params_file.read_text(),
              'eha.params_file': str(params_file)} if params_file else {}
    if overrides:
        custom['eha.overrides'] = overrides
    w = BagWriter(path, chunk_bytes=chunk_bytes, custom_data=custom)
    q = [contract_qos(True, 10, False)]
    conns = {n: w.add_topic(f'{ns}/{n}', JS, q) for n in (
        C.JOINT_STATES.name, C.VALVE_COMMAND.name, C.CONTROLLER_STATE.name,
        C.APPLIED_CURRENT.name) + ((C.GROUND_TRUTH.name,) if mode != 'hardware' else ())}
    clock = w.add_topic('/clock', 'rosgraph_msgs/msg/Clock', q) if mode == 'lockstep' else None
    dt = 1_000_000
    epoch = 0 if mode == 'lockstep' else 1_700_000_000 * 10**9
    rx0 = 1_700_000_000 * 10**9 + 5 * 10**8
    a = res.params['eha_sim']['A']
    for k in range(len(res.t)):
        if k in drop:
            continue
        st = epoch + k * dt
        rx = rx0 + k * dt if mode == 'lockstep' else st + 50_000
        if clock is not None:
            w.write(clock, rx, store.serialize_cdr(T['rosgraph_msgs/msg/Clock'](
                clock=stamp(st)), 'rosgraph_msgs/msg/Clock'))
        y = res.y[k]
        w.write(conns[C.JOINT_STATES.name], rx,
                js(st, ['eha_joint'], [y[0]], [y[1]], [C.force_from_pressure(a, y[2])]))
        if mode != 'hardware':
            x = res.x[k]
            w.write(conns[C.GROUND_TRUTH.name], rx + 1000, js(
                st, [n for n, _ in C.GROUND_TRUTH_SIGNALS],
                [x[0], x[1], x[2], res.mL[k], res.tau[k]]))
        lat = 3 * dt if k in late else (latency_ns or {}).get(k, 200_000)
        sig = [res.x[k][0] - res.ref[k][0], res.ref[k][0], res.mL_hat[k], res.tau_hat[k], 0.0,
               res.u[k]]
        w.write(conns[C.CONTROLLER_STATE.name], rx + lat,
                js(st, [n for n, _ in C.CONTROLLER_SIGNALS], sig))
        w.write(conns[C.VALVE_COMMAND.name], rx + lat, js(st, ['eha_joint'], [], [], [res.u[k]]))
        w.write(conns[C.APPLIED_CURRENT.name], rx + dt, js(st, ['eha_joint'], [], [],
                                                          [res.u_applied[k]]))
    w.close()
    return path
