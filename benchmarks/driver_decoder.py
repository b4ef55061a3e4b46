#!/usr/bin/env python3
"""Decoder throughput and fuzzing of marcha_codec / BoardStream.

    python benchmarks/driver_decoder.py [--fuzz 1000000] [--seed 0]

1. ``marcha_codec.decode`` on valid frames (frames/s).
2. ``BoardStream.handle`` (decode + assembly + scaling) on a valid stream (frames/s).
3. Fuzz: ``--fuzz`` random frames (random 11-bit id, DLC 0-8, random bytes, biased so
   that half hit this board's ids) through ``BoardStream.handle``: counts exceptions
   escaping (must be 0) and what the counters classified.
"""
import argparse
import os
import random
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "src", "imu_driver"))

from imu_driver.bridge_core import BoardStream  # noqa: E402
from imu_driver.firmware import marcha_codec as codec  # noqa: E402

ap = argparse.ArgumentParser()
ap.add_argument("--fuzz", type=int, default=1_000_000)
ap.add_argument("--seed", type=int, default=0)
opts = ap.parse_args()
rng = random.Random(opts.seed)

frames = []
for k in range(20000):
    frames.append((codec.ID_SYNC, codec.encode_sync(k)))
    frames.append((codec.accel_id(2), codec.encode_sample(k, 1, -2, 4096)))
    frames.append((codec.gyro_id(2), codec.encode_sample(k, 30, 0, -7)))
t = time.perf_counter()
for can_id, data in frames:
    codec.decode(can_id, data)
dt_dec = time.perf_counter() - t

stream = BoardStream(2)
stream.handle(codec.config_id(2), codec.encode_config(8, 1000, 100, 3, 0), 0.0)
t = time.perf_counter()
for i, (can_id, data) in enumerate(frames):
    stream.handle(can_id, data, 1000.0 + i * 0.01 / 3)
dt_stream = time.perf_counter() - t

print("| stage | frames | frames/s |")
print("|---|---|---|")
print(f"| marcha_codec.decode | {len(frames)} | {len(frames) / dt_dec:,.0f} |")
print(f"| BoardStream.handle (valid stream) | {len(frames)} | {len(frames) / dt_stream:,.0f} |")

fuzz = BoardStream(2)
escaped = 0
t = time.perf_counter()
ids = list(codec.board_ids_of(2))
for i in range(opts.fuzz):
    can_id = rng.choice(ids) if rng.random() < 0.5 else rng.randrange(0x800)
    data = bytes(rng.getrandbits(8) for _ in range(rng.randrange(9)))
    try:
        fuzz.handle(can_id, data, 1000.0 + i * 1e-4)
    except Exception as exc:  # noqa: BLE001 - this is what the fuzzer counts
        escaped += 1
        if escaped <= 5:
            print(f"ESCAPED: {type(exc).__name__}: {exc} for id {can_id:#x} data {data.hex()}")
dt_fuzz = time.perf_counter() - t
print(f"\nfuzz: {opts.fuzz} random frames in {dt_fuzz:.1f} s, exceptions escaping: {escaped}")
print("classified:", {k: v for k, v in fuzz.counters.items() if v})
sys.exit(1 if escaped else 0)
