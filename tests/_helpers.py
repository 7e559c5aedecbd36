"""Small helpers shared by test modules (import as ``from _helpers import ...``)."""


def rounded(x, digits: int = 7):
    """Floats (nested in dicts and lists) to ``digits`` significant digits.

    numpy's SIMD sums differ in the last bit between processes (memory alignment), and the
    free-camera attitude bounds amplify that to ~1e-9 relative: results from two processes
    agree to the digits kept here.
    """
    if isinstance(x, float):
        return float(f"{x:.{digits}g}")
    if isinstance(x, dict):
        return {k: rounded(v, digits) for k, v in x.items()}
    if isinstance(x, list):
        return [rounded(v, digits) for v in x]
    return x
