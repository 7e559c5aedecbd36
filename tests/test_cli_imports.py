"""``startrack --help`` imports no heavy library, and the literals the parser repeats equal the library's values."""

import dataclasses
import subprocess
import sys

import pytest
from _helpers import modules_after

HEAVY = (
    "numpy",
    "scipy",
    "numba",
    "llvmlite",
    "mrcal",
    "cv2",
    "matplotlib",
    "astropy",
    "rerun",
    "tqdm",
    "PIL",
    "tifffile",
)


def _modules_after(code: str) -> set[str]:
    """Top-level packages imported by a fresh interpreter that runs ``code``."""
    return {m.split(".")[0] for m in modules_after(code)}


@pytest.mark.parametrize(
    "code",
    [
        "import startrack",
        "import startrack.cli as c; c.build_parser()",
        "import startrack.cli as c\ntry:\n c.main(['identify', '--help'])\nexcept SystemExit:\n pass",
    ],
)
def test_parser_imports_no_heavy_library(code):
    loaded = _modules_after(code)
    assert "startrack" in loaded
    assert not loaded & set(HEAVY), f"{code!r} imports {sorted(loaded & set(HEAVY))}"


def test_every_subcommand_is_registered():
    from startrack.cli import SUBCOMMANDS, build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    assert sorted(sub.choices) == sorted(SUBCOMMANDS)


def test_refine_modes_equal_the_centroid_stage():
    from startrack.centroid import REFINE_MODES
    from startrack.cli import centroid

    assert centroid.REFINE_MODES == tuple(REFINE_MODES)


def test_solver_option_defaults_equal_solver_config():
    from startrack.app.solver import METHODS, SolverConfig
    from startrack.cli import build_parser, solver_options

    assert solver_options.METHODS == tuple(METHODS)
    default = SolverConfig()
    for name, value in solver_options.DEFAULTS.items():
        assert getattr(default, name) == value, name
    # no option given: exactly the default configuration
    args = build_parser().parse_args(["identify", "x.png"])
    assert solver_options.solver_config(args) == default
    args = build_parser().parse_args(["calibrate", "DIR", "--method", "ndsia", "--n-sigma", "4", "--paper"])
    assert solver_options.solver_config(args) == dataclasses.replace(
        default, method="ndsia", n_sigma=4.0, improved=False
    )


def test_false_field_defaults_equal_eval_config():
    from startrack.app.evaluate import EvalConfig
    from startrack.cli import build_parser, evaluate

    for name, value in evaluate.FALSE_FIELD_DEFAULTS.items():
        assert getattr(EvalConfig, name) == value, name
    assert build_parser().parse_args(["evaluate", "S", "-o", "O"]).false_fields == EvalConfig.false_fields


def test_centroid_tuning_defaults_equal_the_centroiders():
    import inspect

    from startrack.centroid import REFINE_MODES, extract_centroids
    from startrack.cli import centroid_options

    assert centroid_options.REFINE_MODES == tuple(REFINE_MODES)
    sig = inspect.signature(extract_centroids).parameters
    for name, value in centroid_options.DEFAULTS.items():
        assert sig[name].default == value, name


@pytest.mark.parametrize(
    "argv",
    [
        ["identify", "a.png", "b.png", "--camera", "c.cameramodel", "--json", "--method", "ndsia"],
        ["calibrate", "DIR", "--camera", "n.cameramodel", "-o", "x.cameramodel"],
        ["evaluate", "S", "-o", "O", "--runs", "3"],
        ["centroid", "a.png", "--json"],
        ["cache", "list"],
    ],
)
def test_one_subcommand_parser_parses_as_the_full_one(argv):
    from startrack.cli import build_parser

    assert vars(build_parser(argv[0]).parse_args(argv)) == vars(build_parser().parse_args(argv))


def test_a_subcommand_imports_no_other_subcommand():
    code = "import startrack.cli as c\ntry:\n c.main(['identify', '--help'])\nexcept SystemExit:\n pass"
    out = subprocess.run(
        [
            sys.executable,
            "-c",
            code + "\nimport sys; print(sorted(m for m in sys.modules if m.startswith('startrack.')))",
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    loaded = set(eval(out.stdout.splitlines()[-1]))
    others = {
        f"startrack.cli.{n}" for n in ("simulate", "calibrate", "evaluate", "camera", "demo", "cache", "fit_scene")
    }
    assert "startrack.cli.identify" in loaded and not loaded & others
    assert "startrack.app.viz" not in loaded
