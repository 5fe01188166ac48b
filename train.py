#!/usr/bin/env python3
"""Train AdaMatcher (JAX): `python train.py --config configs/synthetic_tiny.json --out runs/NAME [--set k=v ...]`.

Re-running with the same --out resumes from the newest readable checkpoint (model, optimizer, step
and the data stream exactly). The resolved config is written next to every checkpoint. Exit codes:
0 done, 2 bad config / input / data or non-finite training, 74 a file of the run could not be written
(a full disk: one line on stderr; what the storage libraries print as they fail goes to
RUN/write_errors.log or RUN/orbax_errors.log),
75 stopped by SIGTERM / SIGINT after writing a checkpoint (re-run to resume).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys

EXIT_PREEMPTED = 75  # SIGTERM / SIGINT: a checkpoint of the current step was written; re-run to resume (sysexits EX_TEMPFAIL)
EXIT_WRITE_FAILED = 74  # a checkpoint or log could not be written (disk full, ...); the message names the newest intact one (EX_IOERR)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", help="JSON config (see configs/); defaults apply for missing keys")
    ap.add_argument("--out", required=True, help="run directory (checkpoints, metrics.jsonl, model.npz)")
    ap.add_argument(
        "--set", nargs="*", action="extend", default=[], metavar="SECTION.KEY=VALUE", help="config overrides, e.g. train.steps=200"
    )
    ap.add_argument("--stop-after", type=int, default=None, help="leave after this many steps (resume later)")
    ap.add_argument("--resume-step", type=int, default=None, help="resume from this checkpoint (default: the newest one that can be read)")
    ap.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    ap.add_argument("--no-progress", action="store_true")
    mp = ap.add_argument_group(
        "multi-process data parallelism (jax.distributed; also JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID)"
    )
    mp.add_argument("--coordinator", help="host:port of process 0")
    mp.add_argument("--num-processes", type=int, help="number of processes")
    mp.add_argument("--process-id", type=int, help="index of this process in [0, num-processes)")
    args = ap.parse_args(argv)
    from adamatcher_jax.training import distributed
    from adamatcher_jax.training.checkpoint import RunWriteError, StderrDiversion, TrainCheckpointError
    from adamatcher_jax.training.loop import NonFiniteError, Preempted, train
    from adamatcher_jax.training.run_config import load_config

    try:
        cfg = load_config(args.config, args.set)
        if not args.print_config:
            distributed.initialize(args.coordinator, args.num_processes, args.process_id)
        if args.print_config:
            print(json.dumps(cfg.to_dict(), indent=2, sort_keys=True))
            return 0
        summary = train(
            cfg,
            args.out,
            progress=not args.no_progress,
            stop_after=args.stop_after,
            resume_step=args.resume_step,
            divert_on_write_failure=True,
        )
    except Preempted as e:
        print(f"\nstopped by {e}", file=sys.stderr)
        return EXIT_PREEMPTED
    except RunWriteError as e:
        err = StderrDiversion.stream()
        bar_open = not args.no_progress and err.isatty()  # end the progress bar's line first
        print(("\n" if bar_open else "") + f"error: {e}", file=err)
        import os

        for f in (sys.stdout, err):
            with contextlib.suppress(Exception):
                f.flush()
        os._exit(EXIT_WRITE_FAILED)  # skip interpreter teardown: orbax's leftover threads would print tracebacks there
    except NonFiniteError as e:
        print(f"\nerror: {e}", file=sys.stderr)
        return 2
    except (FileNotFoundError, ImportError, KeyError, ValueError, TrainCheckpointError) as e:
        msg = e.args[0] if isinstance(e, KeyError) and e.args else e  # KeyError's str() is a repr
        print(f"error: {msg}", file=sys.stderr)
        return 2
    if distributed.is_main():
        print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    from adamatcher_jax.runtime import restart_with_huge_pages  # (XLA:CPU's large buffers; adamatcher_jax/runtime.py)

    restart_with_huge_pages()
    sys.exit(main())
