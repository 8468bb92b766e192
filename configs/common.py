"""Shared config pieces: capture spaces, the default model/optimiser settings,
``parse_arg`` for ``get_config("a,b=1")`` variants, and ``validate`` which
fails fast on configs that cannot work.

Every geometric constant carries its unit in the name or comment: millimetres
(mm) for world lengths, voxels for grid shapes, pixels (px) for images.
"""

import ml_collections


def parse_arg(arg, **defaults):
    """Parses ``"cpu,heads=4"`` into a ConfigDict over ``defaults``.

    Bare words set a boolean default to True; ``k=v`` casts v to the type of
    the default. Unknown keys are an error, so typos fail loudly.
    """
    out = ml_collections.ConfigDict(defaults)
    for item in filter(None, (arg or "").split(",")):
        name, _, value = item.partition("=")
        if name not in defaults:
            raise ValueError(f"config arg {name!r} unknown; expected one of {sorted(defaults)}")
        default = defaults[name]
        if not value:
            out[name] = True
        elif isinstance(default, bool):
            out[name] = value.lower() in ("1", "true", "yes")
        else:
            out[name] = type(default)(value)
    return out


# Capture spaces of PROTOCOLS.md 1.5 (centre and size in mm, CPN grid in voxels).
SPACES = {
    "shelf": dict(center_mm=(450.0, -320.0, 800.0), size_mm=(8000.0, 8000.0, 2000.0),
                  cpn_shape=(80, 80, 20)),
    "campus": dict(center_mm=(3000.0, 4500.0, 1000.0), size_mm=(12000.0, 12000.0, 2000.0),
                   cpn_shape=(80, 80, 20)),
    "panoptic": dict(center_mm=(0.0, -500.0, 800.0), size_mm=(8000.0, 8000.0, 2000.0),
                     cpn_shape=(80, 80, 20)),
}
