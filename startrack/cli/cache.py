"""``startrack cache``: list, prune or clear the on-disk database cache."""

from __future__ import annotations

import sys


def add_parser(sub) -> None:
    p = sub.add_parser(
        "cache",
        help="list, prune or clear the database cache",
        description="The identification databases and the parsed catalogue are cached in "
        "$STARTRACK_CACHE_DIR (default ~/.cache/startrack), one file per set of inputs. "
        "Writing a database prunes the folder to $STARTRACK_CACHE_MAX_MB (default 4096 "
        "MiB), least recently used first.",
        epilog="exit status: 0 on success, 1 for an input/output error, 2 for a usage error",
    )
    p.add_argument(
        "action",
        choices=["list", "prune", "clear"],
        help="list: files by last use; prune: remove the least recently used down to the cap; "
        "clear: remove every cache file",
    )
    p.add_argument(
        "--max-mb", type=float, metavar="MIB", help="the cap for prune (default $STARTRACK_CACHE_MAX_MB or 4096)"
    )
    p.add_argument("-q", "--quiet", action="store_true", help="print nothing")
    p.set_defaults(func=run)


def run(args) -> int:
    from startrack import cachedir
    from startrack.io_util import cache_dir

    say = (lambda *a: None) if args.quiet else print
    folder = cache_dir()
    if args.action == "list":
        items = cachedir.entries(folder)
        for e in items:
            say(cachedir.describe(e))
        total = sum(e.size_bytes for e in items)
        say(
            f"{len(items)} file(s), {total / 2**20:.1f} MiB in {folder} (cap {cachedir.max_cache_bytes() / 2**20:.0f} "
            f"MiB, ${cachedir.ENV_MAX_MB})"
        )
        return 0
    if args.action == "prune":
        removed = cachedir.prune(cachedir.max_cache_bytes(args.max_mb), folder=folder)
    else:
        removed = cachedir.clear(folder)
    freed = sum(e.size_bytes for e in removed)
    say(f"removed {len(removed)} file(s), {freed / 2**20:.1f} MiB from {folder}")
    if removed and args.action == "clear":
        print("startrack cache: databases are rebuilt on next use", file=sys.stderr)
    return 0
