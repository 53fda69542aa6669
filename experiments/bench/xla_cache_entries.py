"""What a warm start reads from XLA's cache (issue #19): each entry's size, and its decompression.

A warm start loads every program from XLA's persistent cache, and on the GPU that load is most of
the start (RESULTS.md, session 26: 95–98 % of each program's load is JAX's cache read). The read
is three steps: the file's bytes, their decompression, and the executable's deserialisation onto
the device. JAX compresses an entry with zstd when `zstandard` is importable, else with zlib. This
probe times the first two steps for every entry of the given caches, as zlib (what is there) and as
zstd (the same bytes compressed again, when `zstandard` is importable), so the third is what is
left of the measured read:

    python -m experiments.bench.xla_cache_entries /tmp/ddpg-first-run-*/cache --json OUT.json

Rows: entry, compressed and raw MB, read s, zlib decompress s, zstd MB and decompress s (median of
`--repeats`).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
import zlib
from pathlib import Path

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
    files = [p for p in root.iterdir() if p.is_file() and not p.name.endswith("-atime")]
    return sorted(files, key=lambda p: p.stat().st_size, reverse=True)


def probe(path: Path, repeats: int) -> dict:
    """One entry: sizes in MB and the read and decompression times in seconds."""
    data = path.read_bytes()
    read_s = _median_seconds(path.read_bytes, repeats)
    try:
        raw = zlib.decompress(data)
    except zlib.error:  # written with zstd: nothing to compare against here
        return {"entry": path.name, "mb": len(data) / 1e6, "read_s": read_s, "codec": "not zlib"}
    row = {
        "entry": path.name,
        "mb": len(data) / 1e6,
        "raw_mb": len(raw) / 1e6,
        "read_s": read_s,
        "zlib_s": _median_seconds(lambda: zlib.decompress(data), repeats),
    }
    try:
        import zstandard
    except ImportError:
        return row
    packed = zstandard.ZstdCompressor().compress(raw)  # what JAX writes with zstandard installed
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
    print(f"{'cache':>28} {'entry':>40} " + " ".join(f"{h:>7}" for h in HEADS))
    for cache in args.caches:
        for path in entries(cache)[: args.top]:
            row = {"cache": str(cache), **probe(path, args.repeats)}
            rows.append(row)
            cells = [f"{row[k]:7.3f}" if k in row else f"{'-':>7}" for k in COLUMNS]
            print(f"{str(cache)[-28:]:>28} {row['entry'][-40:]:>40} {' '.join(cells)}", flush=True)
    if args.json:
        args.json.write_text(json.dumps({"rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
