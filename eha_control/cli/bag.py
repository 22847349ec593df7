"""``eha bag``: bag utilities, ``info`` and ``repair`` (``eha_control.bag``)."""

from __future__ import annotations

import argparse
import json
import sys

from eha_control.bag import BagError, bag_info, repair

__all__ = ['main']


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog='eha bag', description=__doc__.split('\n')[0])
    sub = p.add_subparsers(dest='cmd', required=True)
    r = sub.add_parser('repair', help='rebuild summary, index and metadata.yaml after a crash')
    r.add_argument('bag', help='bag folder')
    r.add_argument('--keep-original', action='store_true',
                   help='keep the damaged file as <name>.mcap.orig')
    i = sub.add_parser('info', help='topics, counts and time range (works on damaged bags)')
    i.add_argument('bag', help='bag folder or .mcap file')
    i.add_argument('--json', action='store_true')
    try:
        args = p.parse_args(argv)
    except SystemExit as e:
        return int(e.code or 0)
    try:
        if args.cmd == 'repair':
            res = repair(args.bag, keep_original=args.keep_original)
            if res['repaired']:
                print(f"repaired {res['path']}: {res['messages']} messages in "
                      f"{res['chunks']} complete chunks kept, {res['bytes_dropped']} "
                      f"trailing bytes dropped")
                for topic, n in sorted(res['topics'].items()):
                    print(f'  {topic}: {n}')
            else:
                print(f"{res['path']}: {res['note']}")
            return 0
        info = bag_info(args.bag)
        if args.json:
            print(json.dumps(info.as_dict(), indent=2))
        else:
            dur = ((info.end_ns - info.start_ns) / 1e9) if info.start_ns is not None else 0.0
            state = 'intact' if info.intact else f'NOT intact ({info.note})'
            print(f'{info.path}: {state}; {info.messages} messages over {dur:.3f} s')
            for topic, c in sorted(info.topics.items()):
                print(f"  {topic:<28} {c['type']:<36} {c['count']}")
        return 0
    except (BagError, OSError) as err:  # unreadable input: one line, exit 2 (as eha report)
        print(f'eha bag: {err}', file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
