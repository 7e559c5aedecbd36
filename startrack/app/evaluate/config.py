"""What an evaluation runs: :class:`EvalConfig`, the tests (:class:`TestCase`, :func:`discover_tests`), the algorithms.

Also the paper's published values (Tables 3 and 4) that the report shows beside ours.
See :mod:`startrack.app.evaluate` for what one run is.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

LEVELS = ("vectors", "images")
LEVEL_LABELS = {"vectors": "vector level", "images": "image level"}
#: our algorithm names -> (Solver method, improved)
ALGORITHMS = {
    "pyramid": ("pyramid", False),
    "pyramid-paper": ("pyramid", False),
    "ndsia": ("ndsia", False),
    "auto": ("auto", True),
}
DEFAULT_ALGORITHMS = ("pyramid", "pyramid-paper", "ndsia", "auto")
#: reproductions of the paper's algorithms as specified: their answers skip the false-match test
PAPER_RULE_ALGORITHMS = ("pyramid-paper", "ndsia")
ALGORITHM_LABELS = {
    "pyramid": "Pyramid",
    "pyramid-paper": "Pyramid (paper's checks)",
    "ndsia": "NDSIA (paper)",
    "auto": "auto (improved chain)",
}
#: ``identify_pyramid`` options of "pyramid-paper": the paper's Pyramid, without this project's extra
#: checks (post-fit residual, focal scale, predicted stars present, a fifth star, close doubles)
PAPER_PYRAMID_CHECKS = dict(
    max_residual_sigma=1e9,
    max_rms_sigma=1e9,
    max_scale_sigma=None,
    min_present_fraction=0.0,
    min_identified=4,
    double_sigma=0.0,
)
PYRAMIDS = ("pyramid", "pyramid-paper")
SWEEP_SIGMAS_ARCSEC = (10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 40.0)
#: a completed run counts as correct (the paper's n_<3°) when its attitude error is below this
LIMIT_DEG = 3.0
#: random fields of the false-match Monte-Carlo: star counts U[lo, hi] (integers) ...
FALSE_FIELD_STARS = (10, 60)
#: ... except this share of dense fields, with U[hi + 1, FALSE_DENSE_MAX_STARS] stars
FALSE_DENSE_SHARE = 0.1
FALSE_DENSE_MAX_STARS = 500
#: random field ``r`` of test ``t`` draws from ``numpy.random.default_rng([seed, t, FALSE_FIELD_OFFSET + r])``
FALSE_FIELD_OFFSET = 1_000_000

#: the paper's Table 3: test -> algorithm -> (n_id %, n_<3° %, t_avg ms)
PAPER_TABLE3 = {
    1: {"pyramid": (100.0, 100.0, 0.139), "ndsia": (84.2, 100.0, 2.812)},
    2: {"pyramid": (41.8, 96.651, 10.833), "ndsia": (79.4, 100.0, 3.799)},
    3: {"pyramid": (9.2, 50.0, 27.778), "ndsia": (21.5, 100.0, 24.261)},
    4: {"pyramid": (100.0, 100.0, 0.141), "ndsia": (81.8, 100.0, 3.403)},
    5: {"pyramid": (100.0, 100.0, 0.140), "ndsia": (53.5, 100.0, 12.606)},
    6: {"pyramid": (41.7, 96.163, 10.887), "ndsia": (77.2, 100.0, 4.319)},
    7: {"pyramid": (10.2, 42.157, 27.641), "ndsia": (14.7, 100.0, 29.381)},
    8: {"pyramid": (75.5, 96.026, 6.918), "ndsia": (75.9, 100.0, 7.057)},
}
#: the paper's Table 4 (Pyramid on Test 6): assumed σ" -> (n_id %, n_<3° %, t_avg ms)
PAPER_TABLE4 = {
    10.0: (41.7, 96.163, 10.887),
    15.0: (74.6, 96.515, 7.155),
    20.0: (93.3, 95.498, 3.629),
    25.0: (98.2, 94.603, 2.648),
    30.0: (99.3, 95.972, 2.931),
    35.0: (99.8, 94.890, 4.045),
    40.0: (99.9, 94.494, 7.264),
}
PAPER_SWEEP_TEST = 6


@dataclass(frozen=True)
class EvalConfig:
    """What to evaluate.

    Attributes
    ----------
    runs : int
        Runs (frames) per test; the paper made 1,000.
    levels : tuple of str
        ``"vectors"`` and/or ``"images"``.
    algorithms : tuple of str
        Keys of :data:`ALGORITHMS`.
    seed : int
        Run ``(test, run)`` draws from ``numpy.random.default_rng([seed, test, run])``.
    sweep_test : int or None
        Test whose frames the Table 4 sweep re-runs with each selected Pyramid (None: no sweep).
    sweep_any_scene : bool
        False (default): the sweep runs only when that test is the paper's own scene (a user's
        ``esa6.toml`` is not the paper's Test 6); True: on whatever scene has that number.
    sweep_sigmas_arcsec : tuple of float
        σ values Pyramid assumes in the sweep.
    peers : bool
        Run the installed peers at image level.
    peer_timeout_ms : float
        Per-frame time limit given to the peers.
    extend : bool
        At image level, identify the remaining centroids by projection after a
        solve (``SolverConfig.extend``); off by default so that the star metrics
        measure the algorithms themselves.
    false_fields : int
        Random fields per test for the false-match Monte-Carlo (0: none), see
        :mod:`startrack.app.evaluate.falsematch`: every field is a false
        identification if anything answers it.
    false_field_stars : tuple of int
        ``(lo, hi)``: a random field holds U[lo, hi] stars (integers) ...
    false_dense_share : float
        ... except this fraction of fields (drawn per field), which hold
        U[hi + 1, false_dense_max_stars] stars.
    false_dense_max_stars : int
        The largest dense field.
    """

    runs: int = 1000
    levels: tuple = ("vectors",)
    algorithms: tuple = DEFAULT_ALGORITHMS
    seed: int = 0
    sweep_test: int | None = PAPER_SWEEP_TEST
    sweep_any_scene: bool = False
    sweep_sigmas_arcsec: tuple = SWEEP_SIGMAS_ARCSEC
    peers: bool = True
    peer_timeout_ms: float = 2000.0
    extend: bool = False
    false_fields: int = 0
    false_field_stars: tuple = FALSE_FIELD_STARS
    false_dense_share: float = FALSE_DENSE_SHARE
    false_dense_max_stars: int = FALSE_DENSE_MAX_STARS

    def __post_init__(self):
        if not isinstance(self.runs, int) or self.runs < 1:
            raise ValueError(f"runs must be an integer >= 1, got {self.runs!r}")
        bad = [lv for lv in self.levels if lv not in LEVELS]
        if bad or not self.levels:
            raise ValueError(f"levels must be among {', '.join(LEVELS)}, got {list(self.levels)!r}")
        bad = [a for a in self.algorithms if a not in ALGORITHMS]
        if bad or not self.algorithms:
            raise ValueError(
                f"unknown algorithm(s) {', '.join(map(repr, bad)) or '(none given)'}: "
                f"expected some of {', '.join(ALGORITHMS)}"
            )
        if any(not (s > 0) for s in self.sweep_sigmas_arcsec):
            raise ValueError(f"sweep sigmas must be > 0 arcsec, got {list(self.sweep_sigmas_arcsec)!r}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        self._check_false_fields()

    def _check_false_fields(self) -> None:
        if not isinstance(self.false_fields, int) or self.false_fields < 0:
            raise ValueError(f"false_fields must be an integer >= 0, got {self.false_fields!r}")
        if self.false_fields and self.runs > FALSE_FIELD_OFFSET:
            raise ValueError(
                f"with false_fields, runs must be <= {FALSE_FIELD_OFFSET} (the fields' seeds start "
                f"there), got {self.runs}"
            )
        lo, hi = (tuple(self.false_field_stars) + (None, None))[:2]
        if len(self.false_field_stars) != 2 or not (isinstance(lo, int) and isinstance(hi, int) and 3 <= lo <= hi):
            raise ValueError(f"false_field_stars must be two integers 3 <= lo <= hi, got {self.false_field_stars!r}")
        if not 0.0 <= self.false_dense_share <= 1.0:
            raise ValueError(f"false_dense_share must be a fraction in [0, 1], got {self.false_dense_share!r}")
        if self.false_dense_share > 0 and not self.false_dense_max_stars > hi:
            raise ValueError(
                f"false_dense_max_stars must exceed false_field_stars[1] = {hi}, got {self.false_dense_max_stars!r}"
            )


@dataclass(frozen=True)
class TestCase:
    """One test: its number (from the file name ``test<N>.toml``) and its scene."""

    number: int
    scene: object  # startrack.scene.Scene

    @property
    def name(self) -> str:
        return self.scene.name

    @property
    def is_paper(self) -> bool:
        """True for the packaged paper scenes (whose Table 3 values are shown beside ours)."""
        return self.scene.name == f"paper-test{self.number}" and self.number in PAPER_TABLE3

    def describe(self) -> dict:
        """The test as plain data for the report: name, source and the scene values the report quotes.

        ``width_px``/``height_px`` (nominal imager), ``false_stars_max`` (false
        stars per frame are U[0, that]), ``centroid_sigma_arcsec`` (the true
        centroid error of Eq. 2), ``assumed_sigma_arcsec`` (what the star-ID
        assumes), ``mag_limit`` (catalogue Hp limit), ``oa_offset_px`` (actual
        minus nominal optical axis, x and y), ``delta_f_px`` and ``centroid_sigma_px_per_axis``
        (Eq. 2's σ per image axis through the actual camera, px: the vector level's bound uses it).
        """
        sc = self.scene
        return {
            "number": self.number,
            "name": self.name,
            "description": sc.scene.description,
            "source": sc.source,
            "paper": self.is_paper,
            "width_px": int(sc.camera.width_px),
            "height_px": int(sc.camera.height_px),
            "false_stars_max": int(sc.false_stars.max_count),
            "centroid_sigma_arcsec": float(sc.centroid_noise.sigma_arcsec),
            "assumed_sigma_arcsec": float(sc.assumed_sigma_arcsec),
            "mag_limit": float(sc.catalog.mag_limit),
            "oa_offset_px": [float(d) for d in sc.delta_xy_px],
            "delta_f_px": float(sc.delta_f_px),
            "centroid_sigma_px_per_axis": _sigma_px_per_axis(sc),
        }


def _sigma_px_per_axis(scene) -> float:
    """Eq. 2's centroid σ per image axis (px) through the scene's actual camera: σ / pixel scale / √2."""
    from startrack.calibrate.synthetic import sigma_px_per_axis

    return sigma_px_per_axis(float(scene.centroid_noise.sigma_arcsec), scene.actual_camera())


def parse_tests(text: str | None) -> tuple[int, ...] | None:
    """``"1,3,7"`` or ``"1-4,8"`` -> (1, 3, 7); None or empty -> None (all tests)."""
    if text is None or not str(text).strip():
        return None
    out = []
    for part in str(text).split(","):
        part = part.strip()
        m = re.fullmatch(r"(\d+)(?:\s*-\s*(\d+))?", part)
        if not m:
            raise ValueError(f"--tests {text!r}: expected test numbers like 1,3,7 or 1-4 (bad part {part!r})")
        lo = int(m.group(1))
        hi = int(m.group(2)) if m.group(2) else lo
        if hi < lo:
            raise ValueError(f"--tests {text!r}: range {part!r} runs backwards")
        out.extend(range(lo, hi + 1))
    return tuple(sorted(set(out)))


def _test_number(path: Path) -> int | None:
    """N of a scene file named ``test<N>.toml`` (``test_3``, ``Test-3`` too), else None."""
    m = re.fullmatch(r"test[_-]?(\d+)", path.stem, flags=re.IGNORECASE)
    return int(m.group(1)) if m else None


def _numbered(names) -> list[int]:
    """Test numbers of scene files in order: ``test<N>`` gives N, any other name the next number after
    the highest of those (in order), so that ``feb16.toml`` is not taken for Test 16."""
    nums = [_test_number(Path(n)) for n in names]
    nxt = max((n for n in nums if n is not None), default=0) + 1
    out = []
    for n in nums:
        if n is None:
            n, nxt = nxt, nxt + 1
        out.append(n)
    return out


def _packaged_cases(path) -> list[TestCase]:
    """The tests of a packaged folder or scene (``scenes/paper``, ``paper``, ``paper/test3``)."""
    from startrack.scene import load_scene, parse_scene

    name = str(path).replace("\\", "/").strip("/").removeprefix("scenes/").removesuffix(".toml")
    root = resources.files("startrack.scenes")
    res = root.joinpath(*name.split("/")) if name else None
    if res is not None and res.is_dir():
        items = sorted((r for r in res.iterdir() if r.name.endswith(".toml")), key=lambda r: r.name)
        return [
            TestCase(n, parse_scene(r.read_text(encoding="utf-8"), f"startrack.scenes:{name}/{r.name}"))
            for n, r in zip(_numbered(r.name for r in items), items)
        ]
    return [TestCase(_numbered([name])[0], load_scene(path))]  # FileNotFoundError if absent


def discover_tests(path, tests=None) -> list[TestCase]:
    """The tests of a scene folder (every ``*.toml``) or of one scene file.

    ``test<N>.toml`` is Test N; other names are numbered after the highest N, in name order
    (one file alone: Test 1).

    ``path`` may also name a packaged folder or scene (``scenes/paper``, ``paper``,
    ``paper/test3``) when no such file exists. ``tests`` keeps only those numbers.
    Raises ``FileNotFoundError`` for a missing path or an empty folder, and
    ``ValueError`` for a bad scene file or a test number that is not there.
    """
    from startrack.scene import load_scene

    p = Path(path)
    wanted = parse_tests(tests) if isinstance(tests, str) else (tuple(tests) if tests else None)
    if p.is_dir():
        files = sorted(p.glob("*.toml"))
        if not files:
            raise FileNotFoundError(f"{p}: no scene files (*.toml) in this folder")
        cases = [TestCase(n, load_scene(f)) for n, f in zip(_numbered(f.name for f in files), files)]
    elif p.is_file():
        cases = [TestCase(_numbered([p.name])[0], load_scene(p))]
    else:
        cases = _packaged_cases(path)
    nums = [c.number for c in cases]
    dup = sorted({n for n in nums if nums.count(n) > 1})
    if dup:
        raise ValueError(f"{p}: several scene files give test number(s) {dup} (name them test<N>.toml)")
    cases.sort(key=lambda c: c.number)
    if wanted is not None:
        missing = [n for n in wanted if n not in nums]
        if missing:
            raise ValueError(
                f"--tests: no test {', '.join(map(str, missing))} in {p} "
                f"(found tests {', '.join(map(str, sorted(nums)))})"
            )
        cases = [c for c in cases if c.number in wanted]
    return cases
