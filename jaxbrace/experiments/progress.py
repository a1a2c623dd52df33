"""Progress of long jobs: a tqdm bar with an ETA on a terminal, plain lines elsewhere.

A bar in a log file is a mess of carriage returns, so when stderr is not a terminal
(CI, `> log.txt`, a batch job) each step prints one line with the same numbers.
"""

import sys
import time

from tqdm import tqdm


def on_terminal() -> bool:
    return sys.stderr.isatty()


class Progress:
    """A counter of `total` steps named `desc`; `update(n)` after each step, or wrap an
    iterable with `Progress.iterate`. Use as a context manager."""

    def __init__(self, total: int, desc: str, unit: str = "step"):
        self.total, self.desc, self.unit = int(total), desc, unit
        self.done, self.start = 0, time.perf_counter()
        self._bar = tqdm(total=self.total, desc=desc, unit=unit, dynamic_ncols=True,
                         file=sys.stderr) if on_terminal() else None

    def update(self, n: int = 1, note: str = ""):
        self.done += n
        if self._bar is not None:
            self._bar.update(n)
            if note:
                self._bar.set_postfix_str(note, refresh=False)
            return
        elapsed = time.perf_counter() - self.start
        rate = self.done / elapsed if elapsed > 0 else float("inf")
        eta = (self.total - self.done) / rate if rate > 0 else float("nan")
        extra = f", {note}" if note else ""
        print(f"  {self.desc}: {self.done}/{self.total} {self.unit}s, {elapsed:.0f} s elapsed, "
              f"~{eta:.0f} s left{extra}", file=sys.stderr, flush=True)

    def close(self):
        if self._bar is not None:
            self._bar.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    @classmethod
    def iterate(cls, items, desc: str, unit: str = "step"):
        items = list(items)
        with cls(len(items), desc, unit) as bar:
            for item in items:
                yield item
                bar.update()
