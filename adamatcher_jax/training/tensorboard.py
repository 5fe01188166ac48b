"""TensorBoard scalars for the training loop, when the `tensorboard` package is installed.

Uses tensorboard's own event-file writer and protos (no TensorFlow, no torch):
`pip install 'adamatcher-jax[tensorboard]'`, then `tensorboard --logdir RUN/tensorboard`.
`metrics.jsonl` is written either way.
"""

from __future__ import annotations

import time
from pathlib import Path


def available() -> bool:
    try:
        import tensorboard.compat.proto.event_pb2  # noqa: F401
        from tensorboard.summary.writer.event_file_writer import EventFileWriter  # noqa: F401
    except ImportError:
        return False
    return True


class ScalarWriter:
    """Scalars to one event file under `log_dir` (step, tag -> float)."""

    def __init__(self, log_dir):
        from tensorboard.compat.proto import event_pb2, summary_pb2
        from tensorboard.summary.writer.event_file_writer import EventFileWriter

        self._event, self._summary = event_pb2, summary_pb2
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self._w = EventFileWriter(str(self.log_dir))

    def scalars(self, step: int, values: dict, prefix: str = "") -> None:
        vals = [
            self._summary.Summary.Value(tag=f"{prefix}{k}", simple_value=float(v))
            for k, v in values.items()
            if isinstance(v, (int, float)) and not isinstance(v, bool)
        ]
        if vals:
            self._w.add_event(self._event.Event(wall_time=time.time(), step=int(step), summary=self._summary.Summary(value=vals)))

    def flush(self) -> None:
        self._w.flush()

    def close(self) -> None:
        self._w.close()


def open_writer(mode, log_dir, log=print):
    """mode: "auto" (a writer if tensorboard is installed, else None), True (required: a clear
    error if it is missing) or False (None)."""
    if mode not in ("auto", True, False):
        raise ValueError(f"train.tensorboard must be 'auto', true or false, got {mode!r}")
    if mode is False:
        return None
    if not available():
        if mode is True:
            raise ImportError("train.tensorboard=true needs the tensorboard package: pip install 'adamatcher-jax[tensorboard]'")
        return None
    log(f"TensorBoard: tensorboard --logdir {log_dir}")
    return ScalarWriter(log_dir)
