"""Cell and phrase formatting of the evaluation's report (:mod:`startrack.app.evaluate.report`): numbers with
"—" for unknown values, "ours (paper's)" cells, test-number ranges, per-test values, the code-version line.
"""

from __future__ import annotations

import math


def _f(x, nd=1) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "—"
    return f"{x:.{nd}f}"


def _ours_paper(x, p, nd=1, pnd=None) -> str:
    s = _f(x, nd)
    return s if p is None else f"{s} ({_f(p, pnd if pnd is not None else nd)})"


def _err(x) -> str:
    if x is None or not math.isfinite(x):
        return "—"
    return f"{x:.1f}" if x < 1e4 else f"{x:.3g}"


def _prob(x) -> str:
    return "—" if x is None else f"{x:.2g}"


def _numbers(nums) -> str:
    """``[4, 5, 6, 8]`` -> ``"4–6, 8"``."""
    nums = sorted(set(nums))
    parts, i = [], 0
    while i < len(nums):
        j = i
        while j + 1 < len(nums) and nums[j + 1] == nums[j] + 1:
            j += 1
        parts.append(f"{nums[i]}" if j == i else f"{nums[i]}–{nums[j]}")
        i = j + 1
    return ", ".join(parts)


def _tests_word(nums) -> str:
    return ("Test " if len(set(nums)) == 1 else "Tests ") + _numbers(nums)


def _per_test(tests, value, fmt=str) -> str:
    """``fmt(value(t))`` when every test has the same value, else ``"a (Tests 1–7), b (Test 8)"``."""
    groups: dict = {}
    for t in tests:
        groups.setdefault(value(t), []).append(t["number"])
    if len(groups) == 1:
        return fmt(next(iter(groups)))
    return ", ".join(f"{fmt(v)} ({_tests_word(n)})" for v, n in sorted(groups.items(), key=lambda kv: min(kv[1])))


def _size(t) -> str:
    return f"{t['width_px']}×{t['height_px']}"


def _code_line(code: dict) -> str:
    if not code.get("git_commit"):
        return ""
    mod = code.get("git_modified_files") or []
    extra = f", with uncommitted changes to {', '.join(f'`{m}`' for m in mod)}" if mod else ""
    return f"Code: startrack commit `{code['git_commit'][:12]}`{extra}.\n"
