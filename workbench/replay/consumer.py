"""A streamed replay through a window consumer: the log's windows handed to a method's
own stage (the TWR methods: :class:`workbench.pipelines.twr_stream.TwrWindows`), which
names the tables and columns it reads, each window's estimates tallied and written by
Parquet row group as :func:`workbench.replay.stream.replay_stream` does for the TDoA ones.
"""

from __future__ import annotations

import resource
import time
from collections.abc import Callable
from pathlib import Path

import pandas as pd

from workbench.logformat.reader import tables_present
from workbench.logformat.stream import iter_windows
from workbench.model.errors import MethodError
from workbench.model.survey import Survey
from workbench.pipelines.config import MethodConfig
from workbench.pipelines.output import PipelineOutput, StageTimer
from workbench.pipelines.twr_params import RangeSource
from workbench.pipelines.twr_stream import TwrWindows, resolve_source
from workbench.replay.stream import (
    _TRUTH_KEEP_NS,
    StreamedReplay,
    _emit,
    _keep_truth,
    _ParquetOut,
)


def twr_consumer(path: Path, survey: Survey, config: MethodConfig, tag: str | None,
                 window_ns: int) -> TwrWindows:
    """Return the window consumer of a TWR method over the log at ``path``."""
    return TwrWindows(survey, config, twr_source(path, config, window_ns), tag)


def twr_source(path: Path, config: MethodConfig, window_ns: int) -> RangeSource:
    """Return where a TWR method's ranges come from in the log at ``path``: for "auto" the
    exchanges when it has an RX FINAL line (the rx frames are read up to the first), else
    its ranges table; MethodError when it has neither."""
    present = tables_present(path)
    has = (lambda t: True) if present is None else present.__contains__
    if RangeSource(config.twr.source) is not RangeSource.AUTO:
        return RangeSource(config.twr.source)
    if not has("rx") and not has("ranges"):
        raise MethodError(f"{path}: neither DS-TWR exchanges (RX FINAL lines) nor a ranges table")
    if not has("ranges"):
        return RangeSource.EXCHANGES
    final = False
    if has("rx"):
        windows = iter_windows(path, window_ns, tables={"rx"}, columns={"rx": ("frame",)})
        final = any((w.table("rx")["frame"].astype(str) == "FINAL").any() for w in windows)
    return resolve_source(config.twr, final)


def replay_consumer(path: Path, consumer: TwrWindows, result: StreamedReplay,
                    out: _ParquetOut | None, window_ns: int,
                    progress: Callable[[float], None] | None, t0: float,
                    on_estimates: Callable[[pd.DataFrame], None] | None = None
                    ) -> StreamedReplay:
    """Return the figures of a window consumer (a TWR method) fed the log's windows, its
    estimates tallied and written window by window (each once its tags' truth has passed
    it, so that it interpolates as in the whole log)."""
    timer = StageTimer()
    present = tables_present(path)
    wait = _TruthWait() if present is None or "truth" in present else None
    truth, start = pd.DataFrame(), None
    try:
        for w in iter_windows(path, window_ns, tables=consumer.tables | {"truth"},
                              columns=consumer.columns):
            result.events += sum(len(w.table(t)) for t in consumer.tables)
            pieces = consumer.feed(w.tables, w.end_ns)
            if wait is None:
                _emit(pieces, result, None, out, timer, on_estimates)
            else:
                oldest = wait.oldest_ns(pieces, w.start_ns - consumer.lag_ns)
                truth = _keep_truth(truth, w.table("truth"), oldest)
                _emit(wait.ready(pieces, w.table("truth"), w.end_ns), result, truth, out, timer,
                      on_estimates)
            start = w.start_ns if start is None else start
            if progress is not None:
                progress((w.end_ns - start) * 1e-9)
        try:
            rest = consumer.flush()
        except MethodError as err:
            raise MethodError(f"{result.method}: {path.name}: {err}") from err
        _emit(rest if wait is None else wait.held + rest, result,
              None if wait is None else truth, out, timer, on_estimates)
    finally:
        if out is not None:
            out.close()
    result.counts = consumer.counts
    result.timings_s = {**consumer.stream.timer.seconds, **timer.seconds}
    result.wall_s = time.perf_counter() - t0
    result.peak_rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return result


class _TruthWait:
    """Holds fixes until the truth of their tag is read past them (the fix is interpolated
    between the truth samples around it), or for at most ``_TRUTH_KEEP_NS``."""

    def __init__(self) -> None:
        self.held: list[PipelineOutput] = []
        self._last_ns: dict[str, int] = {}

    def oldest_ns(self, pieces: list[PipelineOutput], oldest_ns: int) -> int:
        """Return the oldest time a fix held or in ``pieces`` may have, at most ``oldest_ns``."""
        times = [int(p.t_ns.min()) for p in self.held + pieces if len(p.t_ns)]
        return min([oldest_ns, *times])

    def ready(self, pieces: list[PipelineOutput], truth: pd.DataFrame, end_ns: int
              ) -> list[PipelineOutput]:
        """Return the pieces, held ones first, whose tags' truth is past them (in order)."""
        if len(truth):
            tags = truth["tag"].astype(str).to_numpy()
            for tag, last in pd.Series(truth["t_ns"].to_numpy()).groupby(tags).max().items():
                self._last_ns[str(tag)] = max(int(last), self._last_ns.get(str(tag), -(2**62)))
        queue, self.held = self.held + pieces, []
        for k, piece in enumerate(queue):
            if not self._passed(piece, end_ns):
                self.held = queue[k:]
                return queue[:k]
        return queue

    def _passed(self, piece: PipelineOutput, end_ns: int) -> bool:
        if not len(piece.t_ns) or end_ns - int(piece.t_ns.max()) > _TRUTH_KEEP_NS:
            return True
        tags = piece.tag
        return all(self._last_ns.get(str(tag), -(2**62)) >= int(piece.t_ns[tags == tag].max())
                   for tag in pd.unique(tags))
