"""The progress display of a run: a bar with steps, cells and an ETA on a terminal or in a Jupyter
notebook, log lines otherwise (:class:`Progress`)."""

from __future__ import annotations

import math
import sys
import time


def _notebook_stream(stream) -> bool:
    """A Jupyter kernel's output stream: it redraws a line on ``\\r`` as a terminal does."""
    return type(stream).__module__.split(".")[0] == "ipykernel"


class Progress:
    """A small progress display: a bar with steps, cells and ETA on a terminal (or in a Jupyter
    notebook), log lines else.

    The ETA is honest about ``max_cells``: a run stops at ``total`` steps or when the tissue has
    ``max_cells`` cells, whichever comes first. Cells grow about exponentially, so the steps to
    ``max_cells`` are estimated from the growth rate so far (``log(cells / start_cells)`` per
    step) and the time per step from the recent steps (the first step compiles: it is left out
    once there are later ones); the bar shows the larger of the two fractions done.
    """

    def __init__(self, total: int, stream=None, enabled: bool = True, width: int = 28,
                 start: int = 0, max_cells: int | None = None, start_cells: int | None = None):
        self.total, self.width = max(int(total), 1), width
        self.start = int(start)  # step number the run starts from (resumed runs, snapshots)
        self.max_cells = int(max_cells) if max_cells else None
        self.start_cells = int(start_cells) if start_cells else None
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.tty = enabled and ((hasattr(self.stream, "isatty") and self.stream.isatty())
                                or _notebook_stream(self.stream))
        self.t0 = time.perf_counter()
        self.last_log = -math.inf
        self.log_every = max(1, self.total // 20)
        self.times: list = []  # (steps done, elapsed s) per update, for the recent rate

    @staticmethod
    def _fmt(s: float) -> str:
        s = int(round(s))
        if s >= 3600:
            return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"
        return f"{s // 60}:{s % 60:02d}"

    def estimate(self, done: int, cells: int, el: float) -> tuple:
        """``(fraction done, seconds left, limited by max_cells)`` after ``done`` steps."""
        steps_left, frac, by_cells = self.total - done, done / self.total, False
        c0, cmax = self.start_cells, self.max_cells
        if cmax and c0 and done and cmax > c0:
            frac_c = math.log(max(cells, c0) / c0) / math.log(cmax / c0)
            if cells > c0:
                rate = math.log(cells / c0) / done  # log-cells per step so far
                left_c = max(math.log(cmax / cells) / rate, 0.0)
                if left_c < steps_left:
                    steps_left, by_cells = left_c, True
            frac = min(max(frac, frac_c), 1.0)
        # Seconds per step over the later half of the time since the first step (which also
        # compiled); steps come back from the device in chunks, so measure over time, not over
        # updates. Before a second point: the first step's time.
        ref = self.times[0] if self.times else (0, 0.0)
        mid = next((p for p in self.times if p[1] >= (ref[1] + el) / 2), ref)
        if done > mid[0] and el > mid[1]:
            ref = mid
        per = (el - ref[1]) / (done - ref[0]) if done > ref[0] and el > ref[1] else (
            el / done if done else 0.0)
        return frac, per * steps_left, by_cells

    def update(self, rec: dict) -> None:
        if not self.enabled:
            return
        step, el = rec["step"] - self.start, time.perf_counter() - self.t0
        done = min(max(step, 0), self.total)
        self.times.append((done, el))
        frac, eta, by_cells = self.estimate(done, int(rec["cells"]), el)
        to = f" to {self.max_cells} cells" if by_cells else ""
        # Step numbers are the run's own (a resumed run goes on from its checkpoint: 4/6, not
        # 1/3); the bar and the ETA count this session's steps.
        at, end = self.start + done, self.start + self.total
        if self.tty:
            n = int(self.width * frac)
            bar = "#" * n + "." * (self.width - n)
            self.stream.write(f"\r[{bar}] {at}/{end} steps  {rec['cells']} cells  "
                              f"{self._fmt(el)} elapsed  ETA {self._fmt(eta)}{to}   ")
            self.stream.flush()
        elif step == 1 or step % self.log_every == 0 or el - self.last_log > 10:
            self.last_log = el
            self.stream.write(f"step {at}/{end} cells {rec['cells']} nodes {rec['nodes']} "
                              f"energy {rec['energy']:.6g} sweeps {rec['sweeps']} "
                              f"elapsed {el:.1f}s eta {eta:.0f}s{to}\n")
            self.stream.flush()

    def say(self, msg: str) -> None:
        """A line saying what a long phase does (compiling, rendering), before it starts."""
        if self.enabled:
            self.stream.write(msg + "\n")
            self.stream.flush()

    def close(self, msg: str = "") -> None:
        if not self.enabled:
            return
        if self.tty:
            self.stream.write("\n")
        if msg:
            self.stream.write(msg + "\n")
        self.stream.flush()


