"""docs/ros_api.md is generated from the contract and the parameter schema: keep it current."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip('rclpy')

from eha_control.cli import ros_doc  # noqa: E402

DOC = Path(__file__).resolve().parent.parent / 'docs' / 'ros_api.md'


def test_ros_api_doc_is_current():
    assert DOC.read_text(encoding='utf-8') == ros_doc.render(), (
        'docs/ros_api.md is stale: python -m eha_control.cli.ros_doc > docs/ros_api.md')


def test_doc_lists_every_topic_and_parameter():
    from eha_control import params as P
    from eha_msgs_py import contract as C

    text = ros_doc.render()
    for t in C.TOPICS:
        assert f'`{t.name}`' in text
    for node, specs in P.SCHEMA.items():
        for name in specs:
            assert f'`{name}`' in text


def test_the_generated_doc_lives_in_docs_only():
    """The README links docs/ros_api.md and carries no copy of it (one generated place)."""
    readme = (Path(__file__).resolve().parent.parent / 'README.md').read_text(encoding='utf-8')
    assert '(docs/ros_api.md)' in readme
    assert '<!-- ros_api:begin -->' not in readme and '### Topics' not in readme
