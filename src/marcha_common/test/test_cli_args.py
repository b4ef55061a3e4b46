"""cli_args: argument types, file checks and run_cli's endings (in-process, plus real signals)."""
import argparse
import math
import os
import signal
import sys
import textwrap

import pytest
from hypothesis import given, settings, strategies as st

from marcha_common import cli_args
from marcha_common.cli_testing import assert_refused, run

FUZZ = settings(max_examples=150, deadline=None)
TEXT = st.one_of(st.text(max_size=30), st.sampled_from(["nan", "-nan", "inf", "-inf", "1e309", "0x10", "1_0",
                                                         " 5 ", "", "1e-320", "-0", "9" * 40]),
                 st.floats(allow_nan=True, allow_infinity=True).map(repr), st.integers().map(str))


@FUZZ
@given(TEXT)
def test_finite_float_accepts_only_finite_values_in_range(text):
    parse = cli_args.finite_float(0.0, 1000.0, lo_open=True)
    try:
        value = parse(text)
    except argparse.ArgumentTypeError as exc:
        assert "\n" not in str(exc)
        return
    assert math.isfinite(value) and 0.0 < value <= 1000.0


@FUZZ
@given(TEXT)
def test_bounded_int_and_seed_accept_only_integers_in_range(text):
    for parse, lo, hi in ((cli_args.bounded_int(-5, 5), -5, 5), (cli_args.seed(), 0, cli_args.SEED_MAX)):
        try:
            value = parse(text)
        except argparse.ArgumentTypeError:
            continue
        assert isinstance(value, int) and lo <= value <= hi


@FUZZ
@given(st.text(max_size=40))
def test_keyed_and_name_list_never_raise_anything_else(text):
    for parse in (cli_args.keyed(cli_args.duration_s(), keys=("pelvis", "foot_r")),
                  cli_args.name_list(("a", "b", "c"))):
        try:
            value = parse(text)
        except argparse.ArgumentTypeError:
            continue
        if isinstance(value, tuple):
            assert value[0] in ("pelvis", "foot_r") and 0 < value[1] <= 24 * 3600
        else:
            assert value and len(set(value)) == len(value) and set(value) <= {"a", "b", "c"}


def test_known_bad_values_are_named_in_one_line():
    cases = [(cli_args.rate_hz(hi=1e3), "0", "outside (0, 1000] Hz"), (cli_args.rate_hz(hi=1e3), "1e12", "outside"),
             (cli_args.duration_s(), "-3", "outside"), (cli_args.finite_float(), "nan", "not a finite number"),
             (cli_args.seed(), "-1", "outside [0, 4294967295]"), (cli_args.bounded_int(1, 4), "1.5", "not an integer"),
             (cli_args.name_list(), ",", "comma-separated"), (cli_args.name_list(), "a,a", "given twice"),
             (cli_args.keyed(float), "pelvis", "KEY=VALUE")]
    for parse, text, needle in cases:
        with pytest.raises(argparse.ArgumentTypeError, match=None) as info:
            parse(text)
        assert needle in str(info.value), (text, str(info.value))


def test_parser_errors_are_one_line(capsys):
    ap = cli_args.ArgumentParser(prog="tool")
    ap.add_argument("--rate", type=cli_args.rate_hz(hi=100.0), required=True)
    with pytest.raises(SystemExit) as info:
        ap.parse_args(["--rate", "inf"])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("tool: error: argument --rate")


@pytest.fixture
def files(tmp_path):
    text = tmp_path / "ok.yaml"
    text.write_text("a: 1\n", encoding="utf-8")
    binary = tmp_path / "bin.yaml"
    binary.write_bytes(bytes(range(256)) * 4)
    latin = tmp_path / "latin.yaml"
    latin.write_bytes("a: 1\nb: café\n".encode("latin-1"))
    truncated = tmp_path / "trunc.yaml"
    truncated.write_bytes("name: é".encode("utf-8")[:-1])
    big = tmp_path / "big.yaml"
    big.write_bytes(b"x" * 2048)
    return dict(text=text, binary=binary, latin=latin, truncated=truncated, big=big, dir=tmp_path,
                missing=tmp_path / "nope.yaml")


def test_read_text_file_refuses_binary_undecodable_oversized_and_missing(files):
    assert cli_args.read_text_file(files["text"]) == "a: 1\n"
    for key, needle in (("binary", "binary"), ("latin", "line 2"), ("truncated", "not UTF-8"),
                        ("missing", "no such file"), ("dir", "is a directory")):
        with pytest.raises(cli_args.CliError, match=needle):
            cli_args.read_text_file(files[key], "file")
    with pytest.raises(cli_args.CliError, match="larger than"):
        cli_args.read_text_file(files["big"], "file", max_bytes=1024)


def test_writable_checks_probe_the_folder(files, tmp_path):
    assert cli_args.check_writable_file(tmp_path / "new.csv") == str(tmp_path / "new.csv")
    with pytest.raises(cli_args.CliError, match="already exists"):
        cli_args.check_writable_file(files["text"])
    assert cli_args.check_writable_file(files["text"], overwrite=True)
    with pytest.raises(cli_args.CliError, match="is a directory"):
        cli_args.check_writable_file(tmp_path)
    with pytest.raises(cli_args.CliError, match="does not exist"):
        cli_args.check_writable_file(tmp_path / "no" / "x.csv")
    with pytest.raises(cli_args.CliError, match="cannot write"):
        cli_args.check_writable_dir("/proc/marcha_bag")       # a read-only file system, even for root
    with pytest.raises(cli_args.CliError, match="already exists"):
        cli_args.check_writable_dir(tmp_path)
    assert cli_args.check_writable_dir(tmp_path, exists_ok=True)
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".marcha-write-probe")]


def _main(kind):
    def main(_argv):
        if kind == "cli":
            raise cli_args.CliError("bad thing\nsecond line")
        if kind == "os":
            open("/nonexistent/dir/file")
        if kind == "bug":
            return {}["key"]
        if kind == "code":
            return 3
        if kind == "interrupt":
            raise KeyboardInterrupt
    return main


@pytest.mark.parametrize("kind, code, needle", [("cli", 2, "error: bad thing second line"),
                                                ("os", 2, "No such file or directory"),
                                                ("bug", 1, "internal error: KeyError"),
                                                ("code", 3, None), ("interrupt", 130, "interrupted")])
def test_run_cli_endings(kind, code, needle, capsys, monkeypatch):
    monkeypatch.delenv(cli_args.DEBUG_ENV, raising=False)
    previous = signal.getsignal(signal.SIGINT)
    assert cli_args.run_cli(_main(kind), [], exit_process=False) == code
    err = capsys.readouterr().err
    assert "Traceback" not in err
    if needle:
        assert err.count("\n") == 1 and needle in err, err
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler or previous is not signal.default_int_handler


SCRIPT = textwrap.dedent("""
    import sys, threading, time
    from marcha_common import cli_args
    def main(argv):
        kind = sys.argv[1]
        if kind == "thread":
            t = threading.Thread(target=lambda: 1 / 0, name="worker"); t.start(); t.join()
            return 0
        if kind == "stuck":          # ignores the first interrupt: the watchdog ends it
            try:
                time.sleep(30)
            except KeyboardInterrupt:
                time.sleep(30)
        print("ready", flush=True)
        time.sleep(30)
    cli_args.run_cli(main)
""")


def test_a_thread_exception_is_one_line(tmp_path):
    script = tmp_path / "cmd.py"
    script.write_text(SCRIPT)
    res = run([sys.executable, str(script), "thread"])
    assert res.returncode == 0 and "Traceback" not in res.stderr
    assert res.stderr.strip().count("\n") == 0 and "ZeroDivisionError" in res.stderr and "worker" in res.stderr


@pytest.mark.parametrize("kind", ["sleep", "stuck"])
def test_sigint_ends_the_command_within_the_grace(tmp_path, kind):
    from marcha_common.cli_testing import interrupt
    script = tmp_path / "cmd.py"
    script.write_text(SCRIPT)
    res = interrupt([sys.executable, str(script), kind], after_s=1.0)
    assert res.returncode == 130 and res.stderr.strip() == "interrupted", res.stderr
    assert res.seconds < 1.6, res.seconds


def test_refusal_helper_counts_lines():
    from marcha_common.cli_testing import Result
    assert_refused(Result(2, "", "error: x\n"), "x")
    with pytest.raises(AssertionError):
        assert_refused(Result(2, "", "usage: ...\nerror: x\n"))
    with pytest.raises(AssertionError):
        assert_refused(Result(2, "", "Traceback (most recent call last):\n"))


def test_output_dir_removes_a_folder_it_made_when_the_work_fails_and_keeps_an_existing_one(tmp_path):
    made = tmp_path / "new"
    with pytest.raises(RuntimeError):
        with cli_args.output_dir(made, "--out"):
            (made / "half.json").write_text("{")
            raise RuntimeError("the work failed")
    assert not made.exists()
    kept = tmp_path / "old"
    kept.mkdir()
    (kept / "earlier.md").write_text("x")
    with pytest.raises(KeyboardInterrupt):
        with cli_args.output_dir(kept, "--out"):
            raise KeyboardInterrupt
    assert (kept / "earlier.md").read_text() == "x"
    with cli_args.output_dir(made, "--out") as path:
        (made / "done.json").write_text("{}")
    assert path == str(made) and (made / "done.json").exists()
    with pytest.raises(cli_args.CliError, match="is not a folder|exists and is not"):
        with cli_args.output_dir(made / "done.json", "--out"):
            pass
