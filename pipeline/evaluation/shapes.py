"""The GT shapes of the development suite, their categories, and the named suites."""

from __future__ import annotations

#: Report order of the categories.
CATEGORY_ORDER: tuple[str, ...] = ("CAD", "open", "garments", "vehicles", "classic")

#: Every GT mesh in ``data/meshes`` (file stem -> category), the one table that
#: decides the category means. Ambiguous ones, decided by looking at the meshes:
#: ``oded_cube_no_bottom`` is a 40-face cube missing its bottom, sharp but open:
#: its missing face is what stresses a method, so it counts as open;
#: ``trimesh_chair_model`` is a closed-looking CAD model with sharp edges (not
#: watertight, but made of parts), so CAD; ``trimesh_wallhole`` is a single open
#: sheet with a hole, so open.
CATEGORIES: dict[str, str] = {
    "abc_00009484": "CAD",
    "fandisk": "CAD",
    "trimesh_featuretype": "CAD",
    "trimesh_plate_holes": "CAD",
    "trimesh_chair_model": "CAD",
    "codimipc_tableCloth": "open",
    "libigl_camelhead": "open",
    "libigl_face": "open",
    "trimesh_wallhole": "open",
    "oded_cube_no_bottom": "open",
    "codimipc_dress_knife_garment_only": "garments",
    "snug_tshirt": "garments",
    "libigl_truck": "vehicles",
    "stanford-bunny": "classic",
    "spot": "classic",
    "libigl_fertility": "classic",
}

#: Methods in report order: ours (two modes) and the peers.
METHODS: tuple[str, ...] = ("ours_adaptive", "ours_baseline", "poisson", "bpa")


def category_of(stem: str) -> str:
    """The category of a shape; unknown shapes are reported as "other", not dropped."""
    return CATEGORIES.get(stem, "other")


#: Named suites: shapes (None = every mesh found), variants, methods, resolution,
#: whether the real scans are run, and the variant used for the previews.
SUITES: dict[str, dict] = {
    # every shape x variant x method + the real scans at 128: about 85 min on the
    # project's 2-core CPU box (results/dev); the same at 256 is "dev256"
    "dev": {
        "shapes": None,
        # run order: the variants where methods differ first, saturated clean last
        "variants": ("noisy", "outliers", "sparse", "clean"),
        "methods": METHODS,
        "resolution": 128,
        "scans": True,
        "preview_variant": "noisy",
    },
    # the product's defaults: the grid from the data ("auto", at most 256)
    "product": {
        "shapes": None,
        "variants": ("noisy", "outliers", "sparse", "clean"),
        "methods": METHODS,
        "resolution": "auto",
        "scans": False,
        "preview_variant": "noisy",
    },
    # the 256 grid: an estimated 4-5 h on 2 CPU cores (minutes on a GPU)
    "dev256": {
        "shapes": None,
        "variants": ("noisy", "outliers", "sparse", "clean"),
        "methods": METHODS,
        "resolution": 256,
        "scans": True,
        "preview_variant": "noisy",
    },
    # CI-sized: two small closed shapes and one open one, one variant, low resolution
    "quick": {
        "shapes": ("spot", "trimesh_plate_holes", "trimesh_wallhole"),
        "variants": ("noisy",),
        "methods": METHODS,
        "resolution": 64,
        "scans": False,
        "preview_variant": "noisy",
    },
}
