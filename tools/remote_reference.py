"""Reference encoder of the handheld remote's 40-byte block (wirelessRemote in LowState).

Written from the wire spec alone, independent of the Rust `Remote::encode`:
head[2] @0, buttons u16 @2, lx f32 @4, rx f32 @8, ry f32 @12, reserve f32 @16, ly f32 @20,
16 idle bytes @24; little-endian; button bits LSB first (R1 0, L1 1, start 2, select 3, R2 4,
L2 5, F1 6, F2 7, A 8, B 9, X 10, Y 11, up 12, right 13, down 14, left 15).

Writes tests/fixtures/remote_blocks.json: each case is the block as hex and what it means.
The head, reserve and idle bytes are filled with junk so a decoder that reads them shows.
"""

import argparse
import json
import struct
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_FIXTURE = REPO_ROOT / "tests" / "fixtures" / "remote_blocks.json"

BUTTONS = ["R1", "L1", "start", "select", "R2", "L2", "F1", "F2",
           "A", "B", "X", "Y", "up", "right", "down", "left"]


def encode(buttons=(), lx=0.0, rx=0.0, ry=0.0, ly=0.0, head=b"\x00\x00", reserve=0.0,
           idle=bytes(16)) -> bytes:
    mask = 0
    for name in buttons:
        mask |= 1 << BUTTONS.index(name)
    block = (head + struct.pack("<H", mask) + struct.pack("<ffff", lx, rx, ry, reserve)
             + struct.pack("<f", ly) + idle)
    assert len(block) == 40
    return block


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


JUNK = dict(head=b"\xa5\x5a", reserve=-7.25, idle=bytes(range(0xe0, 0xf0)))
CASES = [
    ("idle", dict()),
    ("estop_L2_B", dict(buttons=["L2", "B"], **JUNK)),
    ("L2_alone", dict(buttons=["L2"], **JUNK)),
    ("B_alone", dict(buttons=["B"])),
    ("estop_with_more_buttons", dict(buttons=["L1", "L2", "B", "up"], **JUNK)),
    ("all_but_B", dict(buttons=[b for b in BUTTONS if b != "B"], **JUNK)),
    ("forward_half", dict(ly=0.5, **JUNK)),
    ("left_stick_left_yaw_right", dict(lx=-0.25, rx=0.75, ly=0.1, ry=-0.9, **JUNK)),
    ("sticks_full", dict(lx=1.0, rx=-1.0, ly=-1.0, ry=1.0)),
    ("within_deadband", dict(lx=0.01, ly=-0.02, rx=0.03, **JUNK)),
]


def build_fixture() -> dict:
    cases = []
    for name, kw in CASES:
        block = encode(**kw)
        cases.append({
            "name": name,
            "hex": block.hex(),
            "buttons": sorted(kw.get("buttons", []), key=BUTTONS.index),
            "lx": f32(kw.get("lx", 0.0)), "rx": f32(kw.get("rx", 0.0)),
            "ry": f32(kw.get("ry", 0.0)), "ly": f32(kw.get("ly", 0.0)),
        })
    return {"note": "wirelessRemote blocks from tools/remote_reference.py (the wire spec)",
            "button_bits": BUTTONS, "cases": cases}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_FIXTURE)
    ap.add_argument("--check", action="store_true", help="exit 1 if the file differs")
    args = ap.parse_args(argv)
    text = json.dumps(build_fixture(), indent=1) + "\n"
    if args.check:
        same = args.out.exists() and args.out.read_text() == text
        print(f"{args.out}: {'up to date' if same else 'DIFFERS'}")
        return 0 if same else 1
    args.out.write_text(text)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
