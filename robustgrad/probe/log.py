"""Where the probe's measurements go: a history of records, JSON lines and TensorBoard scalars."""

from __future__ import annotations

import json
import math
import operator
import pathlib
from collections.abc import Mapping
from typing import Any, Optional, Union

from robustgrad.probe.report import TailReport

__all__ = ["ProbeLog", "TagValue", "check_tags"]

TagValue = Union[str, int, float, bool, None]
_RESERVED_TAGS = ("step", "group")


def check_tags(tags: Optional[Mapping[str, TagValue]]) -> dict[str, TagValue]:
    """`tags` as a dict if they are JSON-able labels (not named `step` or `group`), else an error."""
    if tags is None:
        return {}
    if not isinstance(tags, Mapping):
        raise TypeError(f"tags must be a mapping name -> str/int/float/bool/None, got {type(tags).__name__}")
    for key, value in tags.items():
        if not isinstance(key, str) or key in _RESERVED_TAGS:
            raise ValueError(f"tag names must be strings other than {_RESERVED_TAGS}, got {key!r}")
        if value is not None and not isinstance(value, (str, int, float, bool)):
            raise ValueError(f"tag {key!r} must be a str, int, float, bool or None (JSON), got {type(value).__name__}")
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"tag {key!r} is {value}: JSON has no NaN/Inf")
    return dict(tags)


class ProbeLog:
    """The records of a probe's measurements: one per group and measurement, in `history`, and written to
    `writer` (TensorBoard) as scalars `"<tag_prefix>/<str tags>/<group>/<statistic>"`.

    Args:
        writer: a `torch.utils.tensorboard.SummaryWriter` (anything with `add_scalar`), or None.
        tag_prefix: first component of the TensorBoard tags.
    """

    def __init__(self, writer: Optional[Any] = None, tag_prefix: str = "tails") -> None:
        if writer is not None and not callable(getattr(writer, "add_scalar", None)):
            raise TypeError(
                f"writer must have add_scalar(tag, value, step), e.g. a torch.utils.tensorboard.SummaryWriter; "
                f"got {type(writer).__name__}"
            )
        self.writer = writer
        self.tag_prefix = tag_prefix
        self.history: list[dict[str, Any]] = []
        self.measurements = 0

    def record(self, reports: dict[Optional[str], TailReport], tags: dict[str, TagValue], step: int) -> None:
        """Append one record per group to `history` and write it to TensorBoard."""
        step = operator.index(step)
        stats = {name: report.to_dict() for name, report in reports.items()}
        clash = sorted({k for flat in stats.values() for k in tags if k in flat})
        if clash:
            raise ValueError(f"tags {clash} clash with statistics of the report: rename them")
        self.measurements += 1
        series = "/".join(v for v in tags.values() if isinstance(v, str))
        for name, flat in stats.items():
            record: dict[str, Any] = {"step": step, **tags}
            if name is not None:
                record["group"] = name
            record.update(flat)
            self.history.append(record)
            if self.writer is not None:
                path = "/".join(part for part in (self.tag_prefix, series, name) if part)
                for key, value in flat.items():
                    self.writer.add_scalar(f"{path}/{key}", value, step)

    def to_jsonl(self, path: Union[str, pathlib.Path]) -> pathlib.Path:
        """Write `history`, one JSON object per line (overwrites `path`); returns the path."""
        path = pathlib.Path(path)
        with path.open("w") as f:
            for record in self.history:
                f.write(json.dumps(record, allow_nan=False) + "\n")
        return path
