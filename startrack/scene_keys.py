"""The schema key of a scene section: a dataclass field with its validation and documentation metadata.

Every section class of :mod:`startrack.scene_schema` and :mod:`startrack.scene_optics` declares its
keys with :func:`_key`; the checks that read the metadata are in :mod:`startrack.scene_schema`.
"""

from __future__ import annotations

from dataclasses import field

_REQUIRED = object()


def _key(
    default=_REQUIRED,
    doc: str = "",
    kind: str = "float",
    lo=None,
    hi=None,
    lo_open=False,
    hi_open=False,
    choices=None,
    lengths=None,
    omit_default=False,
):
    """A schema key: a dataclass field with validation metadata.

    ``kind`` is one of ``float``, ``int``, ``bool``, ``str``, ``floats`` (a list of
    numbers), ``strs``. ``lo``/``hi`` bound numbers (each element of a list);
    ``lengths`` lists the allowed lengths of a list. ``omit_default``: the key is
    left out of a written scene while it has its default (keys added after scene
    copies existed, so that an old scene writes the same ``scene.toml``).
    """
    meta = dict(
        omit_default=omit_default,
        doc=doc,
        kind=kind,
        lo=lo,
        hi=hi,
        lo_open=lo_open,
        hi_open=hi_open,
        choices=choices,
        lengths=lengths,
        required=default is _REQUIRED,
    )
    if default is _REQUIRED:
        return field(default=None, metadata=meta)
    if isinstance(default, list):
        return field(default_factory=lambda d=tuple(default): d, metadata=meta)
    return field(default=default, metadata=meta)
