# Runs under CPython and MicroPython alike (no f-strings, no typing); prints a transcript
# that must be identical on both. Imports the firmware's flat modules.
import struct

import marcha_codec as codec
import mpu6050
import sampler


def hexs(b):
    return "".join("%02x" % x for x in b)


fails = 0


def check(name, cond):
    global fails
    if not cond:
        fails += 1
        print("FAIL " + name)


# 1. codec round trips over a deterministic sweep
n = 0
seed = 12345
for _ in range(300):
    seed = (seed * 1103515245 + 12345) & 0x7FFFFFFF
    board = 1 + seed % 15
    x = (seed >> 3) % 65536 - 32768
    y = (seed >> 7) % 65536 - 32768
    z = (seed >> 11) % 65536 - 32768
    seq = seed & 0xFFFF
    d = codec.encode_sample(seq, x, y, z)
    check("accel", codec.decode(codec.accel_id(board), d) == (codec.KIND_ACCEL, board, seq, x, y, z))
    check("gyro", codec.decode(codec.gyro_id(board), d) == (codec.KIND_GYRO, board, seq, x, y, z))
    c = seed * 7 & codec.SYNC_COUNTER_MASK
    check("sync", codec.decode(codec.ID_SYNC, codec.encode_sync(c)) == (codec.KIND_SYNC, 0, c))
    n += 3
print("roundtrips " + str(n))
print("sample " + hexs(codec.encode_sample(0x1234, -1, 32767, -32768)))
print("sync " + hexs(codec.encode_sync(0x1EADBEEF)))
print("config " + hexs(codec.encode_config(8, 1000, 100, 3, 5)))
print("status " + hexs(codec.encode_status(1, 0, 8, 1000, 3, 100, 513, 7)))
print("decode_status " + repr(codec.decode(0x072, codec.encode_status(1, 2, 16, 2000, 15, 500, 65535, 0))))

# 2. bad frames raise DecodeError only
bad = [(0x022, b"\x00" * 7), (0x010, b"\x00" * 8), (0x020, b"\x00" * 8), (0x0F2, b"\x00" * 8),
       (0x062, bytes([2, 8, 232, 3, 100, 0, 3, 0])), (0x900, b"")]
caught = 0
for can_id, data in bad:
    try:
        codec.decode(can_id, data)
    except codec.DecodeError:
        caught += 1
print("bad_frames_caught " + str(caught) + "/" + str(len(bad)))
check("bad", caught == len(bad))
check("unwrap", codec.unwrap16(2, 65534) == 65538 and codec.unwrap16(65535, 65536) == 65535)

# 3. register maths
print("registers " + repr(mpu6050.config_registers(8, 1000, 100)))
print("dlpf " + repr([mpu6050.dlpf_for_rate(r) for r in (50, 100, 200, 500)]))
print("burst " + repr(mpu6050.parse_burst(struct.pack(">hhhhhhh", 4096, -1, 2, 0, -32768, 5, 32767))))
print("sd " + repr(mpu6050.sd_line((4096, 0, -4096, 328, 0, -164), 8, 1000)))


# 4. sampling state machine with a register-file sensor
class RegI2C:
    def __init__(self):
        self.regs = bytearray(128)
        self.regs[0x75] = 0x68
        self.fail = 0

    def mem_write(self, data, addr, memaddr, timeout=0):
        self.regs[memaddr] = data

    def mem_read(self, buf, addr, memaddr, timeout=0):
        if self.fail:
            self.fail -= 1
            raise OSError(110)
        for i in range(len(buf)):
            buf[i] = self.regs[memaddr + i]


sent = []


def send(can_id, payload):
    sent.append(codec.decode(can_id, payload))


i2c = RegI2C()
burst = struct.pack(">hhhhhhh", 100, 200, 4096, 0, -5, 6, 7)
for i in range(14):
    i2c.regs[0x3B + i] = burst[i]
s = sampler.Sampler(1, mpu6050.Mpu6050(i2c), send, sync_master=True)
s.start(0)
for t in range(5):
    if t == 2:
        i2c.fail = 1
    s.timer_event()
    s.service(t * 10)
s.service(1010)
for f in sent:
    print("tx " + repr(f))
check("state", s.state == sampler.STATE_RUN and s.i2c_errors == 1)
sent.clear()
fr = sampler.Sampler(5, mpu6050.Mpu6050(i2c), send, free_running=True)   # no SYNC, own timer
fr.start(0)
for t in range(2):
    fr.timer_event()
    fr.service(t * 10)
for f in sent:
    print("free " + repr(f))
check("free-running", not [f for f in sent if f[0] == codec.KIND_SYNC])

# 5. MicroPython only: the interrupt handlers' work (timer_event / sync_event) must not
# allocate (on the board they run with the heap locked). "MP:" lines are not compared.
try:
    import micropython
except ImportError:
    micropython = None
if micropython is not None and hasattr(micropython, "heap_lock"):
    s2 = sampler.Sampler(2, mpu6050.Mpu6050(i2c), send, sync_master=True)
    s2.counter = codec.SYNC_COUNTER_MASK - 1
    micropython.heap_lock()
    try:
        for _ in range(4):
            s2.timer_event()
            s2.pending_sync = None
        s2.sync_event(codec.SYNC_COUNTER_MASK)
        s2.sync_event(5)
        ok = True
    except MemoryError:
        ok = False
    micropython.heap_unlock()
    print("MP: isr_alloc_free " + str(ok) + " counter " + str(s2.counter) + " overruns " + str(s2.overruns))
    check("isr alloc", ok and s2.counter == 2 and s2.overruns == 1)
print("ALL OK" if fails == 0 else "FAILURES " + str(fails))
