"""``ros2 run validation repair BAG``: make a bag readable after a crash or damage
(SIGKILL, power loss, disk full, flipped bytes).

Each damaged MCAP file of the bag is rewritten from its intact chunks (a damaged chunk is
dropped and the scan resumes at the next sound record; a torn tail, at most the recorder's
flush period, is dropped) with a proper summary and footer, and ``metadata.yaml`` is
rebuilt from the messages actually present.  What was dropped is listed per topic
(count, seconds from the bag's start).  Intact files are left as they are.  Damaged
originals are kept as ``<file>.orig`` (``.orig.1``... if taken) unless ``--no-backup``.
A bag still being written (its writer's lock is held) and an unfinished offline output
are refused.  Exit code 0 on success, 2 (one line on stderr) if the bag cannot be repaired.
"""
from __future__ import annotations

import sys


def main(args=None):
    """Console entry point: one ``error:`` line and exit 2 for any bad input, never a traceback."""
    try:
        from marcha_common import cli_args   # imported here: a Ctrl-C while importing is answered too
        from validation.bag_metadata import BagError
    except KeyboardInterrupt:
        _interrupted()
    # The grace covers finishing the atomic swap of the file being replaced.
    cli_args.run_cli(_main, args, expected=(BagError,), interrupt_grace_s=10.0)


def _interrupted():
    print("error: repair interrupted; each file of the bag is as it was or repaired "
          "(a file is replaced only once its repaired copy is complete)", file=sys.stderr)
    sys.exit(130)


def _main(args):
    try:
        _repair(args)
    except KeyboardInterrupt:  # a bag is only ever swapped whole
        _interrupted()


def _repair(args):
    from marcha_common import cli_args
    from validation.bag_repair import describe_dropped, repair_bag
    from validation.bag_metadata import BagError
    ap = cli_args.ArgumentParser(prog="ros2 run validation repair", description=__doc__.split("\n\n")[0])
    ap.add_argument("bag", help="bag directory")
    ap.add_argument("--no-backup", action="store_true", help="do not keep damaged originals as .orig")
    opts = ap.parse_args(args if args is not None else sys.argv[1:])
    try:
        reports = repair_bag(opts.bag, backup=not opts.no_backup)
    except BagError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    except OSError as exc:
        print(f"error: {opts.bag}: {exc.strerror or exc}", file=sys.stderr)
        sys.exit(2)
    starts = [r.first_log_time_ns for r in reports if r.first_log_time_ns is not None]
    starts += [d.start_ns for r in reports for d in r.dropped if d.start_ns is not None]
    origin = min(starts, default=None)
    for r in reports:
        if not r.problem:
            print(f"{r.file}: {r.messages} messages, intact")
            continue
        print(f"{r.file}: {r.messages} messages kept in {r.kept_chunks} chunks, repaired ({r.problem}; "
              f"{r.torn_bytes} bytes dropped)" + (f"; original kept as {r.backup}" if r.backup else ""))
        for d in r.dropped:
            print(f"  dropped {describe_dropped(d, origin)}")
    sys.exit(0)


if __name__ == "__main__":
    main()
