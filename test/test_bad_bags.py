"""Unreadable bags are one line and exit 2 (issue 15): rows 4-5 of its table, item 3.

A YAML file given as the bag, random bytes named x.mcap, a folder without an MCAP file, a
file instead of a folder, a valid MCAP of other topics: ``eha report`` (and ``eha bag``) say
"not a bag: ..." naming the file, exit 2, never a traceback, and write nothing.
"""

from __future__ import annotations

import random
from pathlib import Path

from eha_control.cli import bag as bag_cli
from eha_control.cli import report as report_cli
from test_bad_input import CONFIG, refuses, run


# --------------------------------------------------------------------------- the table rows


def test_row4_a_yaml_file_given_as_the_bag(tmp_path: Path) -> None:
    line = refuses(report_cli.main, 'eha report', str(CONFIG / 'eha.yaml'), '--out',
                   str(tmp_path / 'out'))
    assert line == f'not a bag: {CONFIG / "eha.yaml"}: not an MCAP file (bad magic)'
    assert not (tmp_path / 'out').exists()


def test_row5_random_bytes_named_x_mcap(tmp_path: Path) -> None:
    d = tmp_path / 'run'
    d.mkdir()
    (d / 'x.mcap').write_bytes(random.Random(5).randbytes(3000))
    want = f'not a bag: {d / "x.mcap"}: not an MCAP file (bad magic)'
    assert refuses(report_cli.main, 'eha report', str(d), '--json') == want
    assert refuses(bag_cli.main, 'eha bag', 'info', str(d)) == want
    assert not (d / 'report').exists()


# ------------------------------------------------------------------ item 3: unreadable bags


def _other_topics_bag(path: Path) -> Path:
    from rosbags.typesys import Stores, get_typestore

    from eha_control.bag import BagWriter

    store = get_typestore(Stores.ROS2_JAZZY)
    msg = store.types['std_msgs/msg/String'](data='hello')
    with BagWriter(path) as w:
        conn = w.add_topic('/chatter', 'std_msgs/msg/String')
        for k in range(10):
            w.write(conn, 1_000_000 * k, store.serialize_cdr(msg, 'std_msgs/msg/String'))
    return path


def test_valid_mcap_of_other_topics_is_not_a_bag_of_this_contract(tmp_path: Path) -> None:
    bag = _other_topics_bag(tmp_path / 'chatter')
    want = (f'not a bag of the eha_joint contract: {bag} holds none of its topics (it holds '
            '/chatter)')
    assert refuses(report_cli.main, 'eha report', str(bag)) == want
    assert refuses(report_cli.main, 'eha report', str(bag / 'chatter.mcap')) == want.replace(
        str(bag), str(bag / 'chatter.mcap'))
    # eha bag info still describes it: it is a valid bag, just not of this contract
    rc, out, _ = run(bag_cli.main, 'info', str(bag))
    assert rc == 0 and '/chatter' in out


def test_folder_without_mcap_and_a_file_instead_of_a_folder(tmp_path: Path) -> None:
    empty = tmp_path / 'empty'
    empty.mkdir()
    (empty / 'metadata.yaml').write_text('not: a bag\n', encoding='utf-8')
    want = f'not a bag: {empty}: no .mcap file in the bag folder'
    assert refuses(report_cli.main, 'eha report', str(empty)) == want
    assert refuses(bag_cli.main, 'eha bag', 'info', str(empty)) == want
    f = tmp_path / 'notes.txt'
    f.write_text('some notes\n', encoding='utf-8')
    assert refuses(report_cli.main, 'eha report', str(f)) == (
        f'not a bag: {f}: not an MCAP file (bad magic)')
    assert refuses(bag_cli.main, 'eha bag', 'repair', str(f)) == f'{f}: not a bag folder'
    short = tmp_path / 'short'
    short.mkdir()
    (short / 's.mcap').write_bytes(b'PK\x03')  # too short for the magic, and not its start
    assert refuses(report_cli.main, 'eha report', str(short)) == (
        f'not a bag: {short / "s.mcap"}: not an MCAP file (too short)')


def test_a_cut_mcap_is_still_a_damaged_bag_not_garbage(tmp_path: Path) -> None:
    """The start of the magic (a recorder killed at once) stays a damaged bag: exit 1."""
    d = tmp_path / 'cut'
    d.mkdir()
    (d / 'cut.mcap').write_bytes(b'\x89MCA')
    rc, _, err = run(report_cli.main, str(d), '--out', str(tmp_path / 'o'))
    assert rc == 1, err
