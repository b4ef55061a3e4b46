"""Two simulated rigs on one machine at once: each on a DDS domain of its own, each bag clean."""
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from marcha_common import contract
from marcha_common.stream_isolation import claim_free_domain


def test_claimed_domains_are_exclusive_until_released():
    base = 100 + int(os.environ.get("ROS_DOMAIN_ID") or 0) % 50
    a = claim_free_domain(base, probe_s=0.0)
    b = claim_free_domain(base, probe_s=0.0)
    try:
        assert a.domain == base and b.domain == base + 1
        a.release()
        c = claim_free_domain(base, probe_s=0.0)
        assert c.domain == base
        c.release()
    finally:
        a.release()
        b.release()


def _raw_stamps(bag):
    from mcap.reader import make_reader

    from marcha_common.cdr import header_stamp_ns
    stamps, flags = {}, []
    for f in sorted(bag.glob("*.mcap")):
        with open(f, "rb") as fh:
            reader = make_reader(fh)
            flags += [m.name for m in reader.iter_metadata() if m.name.startswith("marcha_st")]
            fh.seek(0)
            for _, channel, msg in make_reader(fh).iter_messages(log_time_order=False):
                if channel.topic.endswith("/" + contract.TOPIC_IMU_RAW):
                    stamps.setdefault(channel.topic, []).append(header_stamp_ns(msg.data))
    return {t: np.array(s) for t, s in stamps.items()}, flags


# Real time on a shared host: a CPU stall of the publishing thread (a tenant, the rest of
# the suite) can break one run; a broken bridge fails every run.
@pytest.mark.flaky(reruns=2)
def test_two_simulated_graphs_at_once_each_record_only_their_own_subject(tmp_path):
    """Two simulated rigs with their recorders (what ``demo`` starts), started together with
    ``--domain auto`` from one ROS_DOMAIN_ID: each on its own domain, each bag one subject."""
    env = dict(os.environ, ROS_DOMAIN_ID=str(100 + int(os.environ.get("ROS_DOMAIN_ID") or 0) % 50),
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    procs = [subprocess.Popen([sys.executable, "-m", "validation.graph", "--sim", "--stages", "rig,record",
                               "--domain", "auto", "--seed", str(seed), "--channel", f"isolation-{os.getpid()}-{seed}",
                               "--record", str(tmp_path / f"bag{seed}")], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True) for seed in (1, 2)]
    try:
        time.sleep(25.0)       # both streaming for a while (start-up under load takes some seconds)
    finally:
        for p in procs:
            p.send_signal(signal.SIGINT)
    outs = [p.communicate(timeout=60)[0] for p in procs]
    for p, out in zip(procs, outs):
        assert p.returncode == 0, out[-4000:]
    domains = [int(re.search(r"DDS domain (\d+)", out).group(1)) for out in outs]
    assert domains[0] != domains[1], domains
    for seed in (1, 2):
        stamps, flags = _raw_stamps(tmp_path / f"bag{seed}")
        assert "marcha_stream_publishers" not in flags, flags
        assert set(stamps) == {f"/{s}/{contract.TOPIC_IMU_RAW}" for s in contract.RIGHT_LEG_SEGMENTS}, stamps.keys()
        for topic, s in stamps.items():
            assert len(s) > 200, (topic, len(s))
            # One stream: stamps go forward. (A loaded bridge's clock model steps back now and
            # then, which the recorder flags; two streams interleaved step back every other sample.)
            assert np.count_nonzero(np.diff(s) <= 0) < 0.01 * len(s), (topic, np.count_nonzero(np.diff(s) <= 0))
            span_s = (s[-1] - s[0]) * 1e-9
            assert len(s) <= 1.02 * (span_s * 100.0 + 1), (topic, len(s), span_s)   # 100 Hz, not twice that
