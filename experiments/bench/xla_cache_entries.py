"""What a warm start reads from XLA's cache (issue #19): each entry's size, and its decompression.

A warm start loads every program from XLA's persistent cache, and on the GPU that load is most of
the start (RESULTS.md, session 26: 95–98 % of each program's load is JAX's cache read). The read
is three steps: the file's bytes, their decompression, and the executable's deserialisation onto
the device. JAX compresses an entry with zstd when it can (Python ≥ 3.14's `compression.zstd`,
else `zstandard` if importable), else with zlib. This probe times the first two steps for every
entry of the given caches, as zlib and as zstd (a zlib entry's bytes compressed again, when
`zstandard` is importable here), so the third is about what is left of the measured read. The
read is timed after a first one, so from the page cache, as a warm start after a cold one finds it:

    python -m experiments.bench.xla_cache_entries /tmp/ddpg-first-run-*/cache --json OUT.json

Rows: entry, codec found, compressed and raw MB, read s, zlib decompress s, zstd MB and decompress
s (median of `--repeats`).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
import zlib
from pathlib import Path

try:  # on the device only where `.whl-zstd` is carried (gpu_calls.sh first_run_serial)
    import zstandard
except ImportError:
    zstandard = None

COLUMNS = ("mb", "raw_mb", "read_s", "zlib_s", "zstd_mb", "zstd_s")
HEADS = ("MB", "raw MB", "read s", "zlib s", "zstd MB", "zstd s")


def _median_seconds(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def entries(cache: Path) -> list[Path]:
    """XLA's entries under a cache directory (its xla/ if it has one), largest first; JAX's
    access-time side files (`*-atime`) left out."""
    root = cache / "xla" if (cache / "xla").is_dir() else cache
    if not root.is_dir():  # a start that failed before its cache existed: no rows, the others kept
        return []
    files = [p for p in root.iterdir() if p.is_file() and not p.name.endswith("-atime")]
    return sorted(files, key=lambda p: p.stat().st_size, reverse=True)


def probe(path: Path, repeats: int) -> dict:
    """One entry: its codec, sizes in MB and the read and decompression times in seconds."""
    data = path.read_bytes()
    row = {"entry": path.name, "mb": len(data) / 1e6, "read_s": _median_seconds(path.read_bytes, repeats)}
    try:
        raw = zlib.decompress(data)
        row.update(codec="zlib", raw_mb=len(raw) / 1e6)
        row["zlib_s"] = _median_seconds(lambda: zlib.decompress(data), repeats)
        packed = zstandard.ZstdCompressor().compress(raw) if zstandard else None  # as JAX writes it
    except zlib.error:  # JAX wrote it with zstd already
        row["codec"], packed = "zstd", data
        if zstandard is not None:
            row["raw_mb"] = len(zstandard.ZstdDecompressor().decompress(data)) / 1e6
    if zstandard is not None:
        row["zstd_mb"] = len(packed) / 1e6
        row["zstd_s"] = _median_seconds(lambda: zstandard.ZstdDecompressor().decompress(packed), repeats)
    return row


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("caches", nargs="+", type=Path, help="cache directories ($DDPG_JAX_CACHE or its xla/)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--top", type=int, default=8, help="the largest entries of each cache")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    rows = []
    print(f"{'cache':>28} {'entry':>40} {'codec':>5} " + " ".join(f"{h:>7}" for h in HEADS))
    for cache in args.caches:
        for path in entries(cache)[: args.top]:
            row = {"cache": str(cache), **probe(path, args.repeats)}
            rows.append(row)
            cells = [f"{row[k]:7.3f}" if k in row else f"{'-':>7}" for k in COLUMNS]
            name, codec = row["entry"][:40], row.get("codec", "?")
            print(f"{str(cache)[-28:]:>28} {name:>40} {codec:>5} {' '.join(cells)}", flush=True)
    if args.json:
        args.json.write_text(json.dumps({"rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
