"""The remote reference encoder against the wire spec's offsets, and its fixture up to date."""

import struct

import remote_reference as R


def test_offsets_from_the_spec():
    b = R.encode(buttons=["R1", "left"], lx=0.5, rx=-0.5, ry=0.25, ly=-1.0, head=b"\x01\x02")
    assert b[:2] == b"\x01\x02"
    assert struct.unpack_from("<H", b, 2)[0] == 0x8001
    assert struct.unpack_from("<f", b, 4)[0] == 0.5
    assert struct.unpack_from("<f", b, 8)[0] == -0.5
    assert struct.unpack_from("<f", b, 12)[0] == 0.25
    assert struct.unpack_from("<f", b, 20)[0] == -1.0
    assert b[24:] == bytes(16)


def test_estop_bits_are_L2_and_B():
    b = R.encode(buttons=["L2", "B"])
    assert struct.unpack_from("<H", b, 2)[0] == (1 << 5) | (1 << 9)


def test_fixture_is_regenerated_by_script():
    assert R.main(["--check"]) == 0
