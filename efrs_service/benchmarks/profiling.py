"""`efrs bench --profile DIR`: each benchmark module run under cProfile, written where the next
person can see where the time goes: the raw profile (`<module>.prof`, for snakeviz or pstats), the
functions that cost most, and the time summed per source file of the project (one file per
pipeline stage), so a stage's share is one line."""

from __future__ import annotations

import cProfile
import io
import pstats
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

T = TypeVar("T")
_PROJECT_DIRS = ("efrs_service", "drivers", "fakes")


def _project_file(filename: str) -> str | None:
    """`efrs_service/perception/stairs.py` for a file of the project, None for anything else."""
    parts = Path(filename).parts
    for i, part in enumerate(parts):
        if part in _PROJECT_DIRS and i + 1 < len(parts):
            return "/".join(parts[i:])
    return None


def per_file(stats: pstats.Stats) -> list[tuple[str, float, int]]:
    """(project file, time in s, calls) costliest first. A file's time is its functions' own time
    plus the own time of the numpy, OpenCV or onnxruntime calls they make directly: what a stage
    costs, wherever its inner loops run. Library time called from libraries stays `<libraries>`."""
    totals: dict[str, list[float]] = defaultdict(lambda: [0.0, 0])
    for (filename, _line, _name), (_cc, calls, own, _cum, callers) in stats.stats.items():  # type: ignore[attr-defined]
        key = _project_file(filename)
        if key is not None:
            totals[key][0] += own
            totals[key][1] += calls
            continue
        for (caller_file, _l, _n), (_c, _calls, caller_own, _ct) in callers.items():
            totals[_project_file(caller_file) or "<libraries>"][0] += caller_own
        if not callers:
            totals["<libraries>"][0] += own
    return sorted(((k, v[0], int(v[1])) for k, v in totals.items()), key=lambda row: -row[1])


def profiled(name: str, out_dir: Path, run: Callable[[], T], top: int = 30) -> T:
    """Runs `run` under cProfile; writes `<name>.prof` and `<name>.txt` into `out_dir`."""
    out_dir.mkdir(parents=True, exist_ok=True)
    profile = cProfile.Profile()
    result = profile.runcall(run)
    profile.dump_stats(str(out_dir / f"{name}.prof"))
    stats = pstats.Stats(profile)
    total = sum(own for _, own, _ in per_file(stats)) or 1.0
    lines = [f"# efrs bench --profile: {name}", "",
             f"time per file, with the library calls it makes (total {total:.3f} s under the profiler):", ""]
    lines += [f"{own:9.3f} s {100 * own / total:5.1f} %  {calls:9d} calls  {key}" for key, own, calls in per_file(stats)]
    for order in ("tottime", "cumulative"):
        text = io.StringIO()
        pstats.Stats(profile, stream=text).strip_dirs().sort_stats(order).print_stats(top)
        lines += ["", f"functions by {order} (top {top}):", text.getvalue()]
    (out_dir / f"{name}.txt").write_text("\n".join(lines))
    return result
