"""The embodiment table shared by every part of ctjax (shared/DESIGN.md, "Conventions")."""

from __future__ import annotations

EMBODIMENTS: tuple[str, ...] = ("human", "legged", "wheeled", "bicycle")
NAVITRACE_NAMES: tuple[str, ...] = ("Human", "Legged Robot", "Wheeled Robot", "Bicycle")
NUM_EMBODIMENTS = len(EMBODIMENTS)


def embodiment_id(e: int | str) -> int:
    """Map an embodiment given by id, ctjax name or NaviTrace name to its integer id.

    Raises ValueError naming the accepted forms for anything else.
    """
    if isinstance(e, bool):
        raise ValueError(f"embodiment: expected an id 0..{NUM_EMBODIMENTS - 1} or a name, got {e!r}")
    if isinstance(e, int) or (hasattr(e, "__index__") and not isinstance(e, str)):
        i = int(e)
        if 0 <= i < NUM_EMBODIMENTS:
            return i
        raise ValueError(f"embodiment: id {i} out of range 0..{NUM_EMBODIMENTS - 1}")
    if isinstance(e, str):
        key = e.strip()
        if key.lower() in EMBODIMENTS:
            return EMBODIMENTS.index(key.lower())
        lowered = [n.lower() for n in NAVITRACE_NAMES]
        if key.lower() in lowered:
            return lowered.index(key.lower())
    raise ValueError(
        f"embodiment: unknown {e!r}; expected one of {list(EMBODIMENTS)} or {list(NAVITRACE_NAMES)} "
        f"or an id 0..{NUM_EMBODIMENTS - 1}"
    )


def embodiment_name(e: int | str) -> str:
    return EMBODIMENTS[embodiment_id(e)]


def navitrace_name(e: int | str) -> str:
    return NAVITRACE_NAMES[embodiment_id(e)]
