"""Per-process resource sampling from ``/proc`` (the soak run, ``cg-sim soak``).

:func:`proc_sample` reads one process: resident memory (``VmRSS``, ``VmHWM`` of
``/proc/<pid>/status``), CPU time (``utime + stime`` of ``/proc/<pid>/stat``, clock ticks
converted to seconds), thread count, and optionally the CPU time of each thread grouped by
its name (``/proc/<pid>/task/<tid>/stat``: Zenoh's runtime threads are named, Python's are
all ``python``).

:class:`ResourceSampler` samples a set of processes every ``period_s`` of *simulated* time
(it is driven by :meth:`ResourceSampler.maybe_sample` from a thread that watches the run's
clock, or called directly) and appends one JSON line per sample to a file, flushed at every
sample, so that a run stopped early still leaves its record.  :func:`summarize` fits the
memory growth (least squares, MB per simulated minute, with its standard error) and the CPU
per process; :func:`plot` draws RSS and CPU share over simulated time.
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path

__all__ = ["ResourceSampler", "proc_sample", "read_samples", "summarize", "plot",
           "linear_fit"]

_CLK_TCK = os.sysconf("SC_CLK_TCK")
_PAGE_KB = os.sysconf("SC_PAGE_SIZE") / 1024.0


def _stat_cpu_s(text: str) -> tuple[str, float]:
    """(comm, utime + stime in s) from the text of a ``stat`` file (comm may hold spaces
    and parentheses: split at the last ``)``)."""
    lpar, rpar = text.index("("), text.rindex(")")
    comm = text[lpar + 1:rpar]
    fields = text[rpar + 2:].split()
    # fields[0] is field 3 (state); utime, stime are fields 14, 15
    return comm, (int(fields[11]) + int(fields[12])) / _CLK_TCK


def proc_sample(pid: int, threads: bool = False) -> dict | None:
    """One sample of process ``pid``; None if it is gone (or a zombie)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
        comm, cpu = _stat_cpu_s(Path(f"/proc/{pid}/stat").read_text())
    except (OSError, ValueError, IndexError):
        return None
    vals = {}
    for line in status.splitlines():
        key, _, rest = line.partition(":")
        if key in ("VmRSS", "VmHWM", "RssAnon", "Threads", "State"):
            vals[key] = rest.strip()
    if vals.get("State", "").startswith(("Z", "X")) or "VmRSS" not in vals:
        return None

    def kb(key: str) -> float:
        v = vals.get(key, "0 kB").split()
        return float(v[0]) if v else 0.0
    out = {"pid": pid, "cpu_s": cpu, "rss_mb": kb("VmRSS") / 1024.0,
           "hwm_mb": kb("VmHWM") / 1024.0, "anon_mb": kb("RssAnon") / 1024.0,
           "threads": int(vals.get("Threads", "0") or 0), "state": vals.get("State", "?")[:1]}
    if threads:
        per: dict[str, float] = {}
        try:
            tids = os.listdir(f"/proc/{pid}/task")
        except OSError:
            tids = []
        for tid in tids:
            try:
                name, c = _stat_cpu_s(Path(f"/proc/{pid}/task/{tid}/stat").read_text())
            except (OSError, ValueError, IndexError):
                continue
            # zenoh's runtime threads are numbered per kind (rx-0, tx-1, ...): group by kind
            base = name.rstrip("0123456789").rstrip("-_") or name
            per[base] = per.get(base, 0.0) + c
        out["thread_cpu_s"] = {k: round(v, 3) for k, v in sorted(per.items())}
    return out


class ResourceSampler:
    """Samples named processes every ``period_s`` of simulated time into ``path`` (JSON
    lines: a header, then one object per sample: ``t_sim_s``, ``wall_s`` since the start,
    the 1-minute load average and ``procs``: name -> :func:`proc_sample` or null).

    ``procs()`` returns the current name -> pid mapping (processes may appear late, die
    and be restarted: each sample reads whatever the mapping says then).
    """

    def __init__(self, path: str | Path, procs: Callable[[], dict[str, int]],
                 period_s: float = 5.0, threads: bool = True, meta: dict | None = None) -> None:
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"sample period must be > 0, got {period_s!r}")
        self.path = Path(path)
        self.procs = procs
        self.period_s = float(period_s)
        self.threads = threads
        self.n = 0
        self._next_t: float | None = None
        self._wall0 = time.monotonic()
        self._fh = open(self.path, "w")
        self._write({"header": True, "period_s": self.period_s, "clk_tck": _CLK_TCK,
                     "ncpu": os.cpu_count(), "started_utc": time.strftime(
                         "%Y-%m-%dT%H:%M:%SZ", time.gmtime()), **(meta or {})})
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def _write(self, obj: dict) -> None:
        self._fh.write(json.dumps(obj) + "\n")
        self._fh.flush()

    def sample(self, t_sim_s: float) -> dict:
        """Take one sample now, stamped ``t_sim_s``."""
        with self._lock:
            rec = {"t_sim_s": round(float(t_sim_s), 4),
                   "wall_s": round(time.monotonic() - self._wall0, 3),
                   "load1": round(os.getloadavg()[0], 2),
                   "procs": {name: proc_sample(pid, self.threads)
                             for name, pid in sorted(self.procs().items())}}
            if not self._fh.closed:
                self._write(rec)
            self.n += 1
            return rec

    def maybe_sample(self, t_sim_s: float | None) -> dict | None:
        """Sample if ``t_sim_s`` reached the next multiple of the period (the first call
        samples at once)."""
        if t_sim_s is None:
            return None
        if self._next_t is None or t_sim_s >= self._next_t - 1e-9:
            self._next_t = (math.floor(t_sim_s / self.period_s + 1e-9) + 1) * self.period_s
            return self.sample(t_sim_s)
        return None

    def watch(self, sim_time: Callable[[], float | None], poll_s: float = 0.1) -> None:
        """Sample from a background thread that reads ``sim_time()`` every ``poll_s`` of
        wall time (None: not started yet) until :meth:`close`."""
        def loop():
            while not self._stop.wait(poll_s):
                try:
                    self.maybe_sample(sim_time())
                except Exception:   # noqa: BLE001 - sampling must never end the run
                    pass
        self._thread = threading.Thread(target=loop, name="cg-resources", daemon=True)
        self._thread.start()

    def close(self, t_sim_s: float | None = None) -> None:
        """Stop the watcher; with ``t_sim_s``, take a last sample first."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if t_sim_s is not None:
            try:
                self.sample(t_sim_s)
            except Exception:   # noqa: BLE001
                pass
        with self._lock:
            if not self._fh.closed:
                self._fh.close()


def read_samples(path: str | Path) -> tuple[dict, list[dict]]:
    """(header, samples) of a sampler's JSON-lines file (a torn last line is skipped)."""
    header, samples = {}, []
    for line in Path(path).read_text().splitlines():
        try:
            obj = json.loads(line)
        except ValueError:
            continue
        if obj.get("header"):
            header = obj
        else:
            samples.append(obj)
    return header, samples


def linear_fit(x, y) -> dict | None:
    """Least-squares line y = a + b x: slope b, its standard error, intercept, n, and the
    residual standard deviation; None with fewer than 3 points or no spread in x."""
    n = len(x)
    if n < 3:
        return None
    mx, my = sum(x) / n, sum(y) / n
    sxx = sum((xi - mx) ** 2 for xi in x)
    if sxx <= 0:
        return None
    b = sum((xi - mx) * (yi - my) for xi, yi in zip(x, y)) / sxx
    a = my - b * mx
    ss = sum((yi - a - b * xi) ** 2 for xi, yi in zip(x, y))
    s = math.sqrt(ss / (n - 2))
    return {"slope": b, "slope_se": s / math.sqrt(sxx), "intercept": a, "n": n,
            "resid_sd": s}


def summarize(samples: list[dict], warmup_s: float = 30.0) -> dict:
    """Per process: first / last / max RSS, the memory growth fit (MB per simulated minute)
    over the samples at ``t_sim_s >= t_first + warmup_s`` (all of them if that leaves fewer
    than 3), CPU seconds per simulated second and mean CPU share of one core (first to last
    sample it was alive in), the CPU of its thread groups over the same span."""
    names = sorted({n for s in samples for n in s["procs"]})
    out = {}
    for name in names:
        pts = [(s["t_sim_s"], s["wall_s"], s["procs"][name]) for s in samples
               if s["procs"].get(name) is not None]
        if not pts:
            out[name] = None
            continue
        # a restarted process (new pid) starts a new segment: the fit uses the longest one
        segs: list[list] = []
        for p in pts:
            if not segs or segs[-1][-1][2]["pid"] != p[2]["pid"]:
                segs.append([])
            segs[-1].append(p)
        seg = max(segs, key=len)
        t0 = seg[0][0]
        fit_pts = [p for p in seg if p[0] >= t0 + warmup_s]
        if len(fit_pts) < 3:
            fit_pts = seg
        fit = linear_fit([p[0] / 60.0 for p in fit_pts], [p[2]["rss_mb"] for p in fit_pts])
        first, last = seg[0], seg[-1]
        dt_sim, dt_wall = last[0] - first[0], last[1] - first[1]
        dcpu = last[2]["cpu_s"] - first[2]["cpu_s"]
        threads = {}
        if "thread_cpu_s" in last[2] and "thread_cpu_s" in first[2]:
            for k, v in last[2]["thread_cpu_s"].items():
                threads[k] = round(v - first[2]["thread_cpu_s"].get(k, 0.0), 3)
        out[name] = {
            "pids": [sg[0][2]["pid"] for sg in segs], "samples": len(pts),
            "t_first_s": first[0], "t_last_s": last[0],
            "rss_first_mb": round(first[2]["rss_mb"], 2), "rss_last_mb": round(last[2]["rss_mb"], 2),
            "rss_max_mb": round(max(p[2]["rss_mb"] for p in seg), 2),
            "hwm_last_mb": round(last[2]["hwm_mb"], 2),
            "rss_fit": None if fit is None else {
                "mb_per_sim_min": round(fit["slope"], 4), "se": round(fit["slope_se"], 4),
                "intercept_mb": round(fit["intercept"], 2), "n": fit["n"],
                "resid_sd_mb": round(fit["resid_sd"], 3),
                "from_t_sim_s": fit_pts[0][0], "to_t_sim_s": fit_pts[-1][0]},
            "cpu_s": round(dcpu, 3),
            "cpu_s_per_sim_s": round(dcpu / dt_sim, 4) if dt_sim > 0 else None,
            "cpu_share": round(dcpu / dt_wall, 4) if dt_wall > 0 else None,
            "thread_cpu_s": threads, "threads_last": last[2]["threads"],
        }
    return out


def plot(samples: list[dict], path: str | Path, title: str = "") -> str:
    """RSS (MB) and CPU share (CPU s per wall s, per sampling interval) over simulated
    time, one line per process."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    names = sorted({n for s in samples for n in s["procs"]})
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    for name in names:
        pts = [(s["t_sim_s"], s["wall_s"], s["procs"][name]) for s in samples
               if s["procs"].get(name) is not None]
        if not pts:
            continue
        t = [p[0] for p in pts]
        line, = ax1.plot(t, [p[2]["rss_mb"] for p in pts], lw=1.2, label=name)
        tc, share = [], []
        for a, b in zip(pts, pts[1:]):
            if a[2]["pid"] == b[2]["pid"] and b[1] > a[1]:
                tc.append(b[0])
                share.append((b[2]["cpu_s"] - a[2]["cpu_s"]) / (b[1] - a[1]))
        ax2.plot(tc, share, lw=1.0, color=line.get_color())
    ax1.set_ylabel("RSS [MB]")
    ax1.grid(alpha=0.3)
    ax1.legend(fontsize=7, ncol=3)
    ax1.set_title(title or "resources per process")
    ax2.set_ylabel("CPU share [core]")
    ax2.set_xlabel("simulated time [s]")
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(str(path), dpi=110)
    plt.close(fig)
    return str(path)
