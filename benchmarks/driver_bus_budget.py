#!/usr/bin/env python3
"""CAN bus budget of marcha protocol v1 (worst-case bit stuffing), from the codec itself.

    python benchmarks/driver_bus_budget.py

Frames/s and load at 1 Mbit/s for 4 and 7 boards at 100/200/500 Hz, and the highest
rate 7 boards can stream at 100 % and at an 80 % design limit.
"""
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "src", "imu_driver"))

from imu_driver.firmware import marcha_codec as codec  # noqa: E402


def max_rate(n_boards, load_limit):
    per_sample = codec.frame_bits_worst_case(codec.DLC_SYNC) + 2 * n_boards * codec.frame_bits_worst_case(8)
    housekeeping = n_boards * 1.5 * codec.frame_bits_worst_case(8)
    return (load_limit * codec.BITRATE - housekeeping) / per_sample


print(f"worst-case frame bits: 8 data bytes {codec.frame_bits_worst_case(8)}, SYNC {codec.frame_bits_worst_case(4)}")
print("| boards | rate (Hz) | frames/s | bits/s | load |")
print("|---|---|---|---|---|")
for n in (4, 7):
    for rate in (100, 200, 500):
        frames, bits, load = codec.bus_budget(n, rate)
        print(f"| {n} | {rate} | {frames:.0f} | {bits:.0f} | {100 * load:.1f} % |")
for n in (4, 7):
    print(f"{n} boards: max rate {max_rate(n, 1.0):.0f} Hz at 100 % load, {max_rate(n, 0.8):.0f} Hz at 80 %")
