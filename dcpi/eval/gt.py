"""Ground-truth helpers: rasterising point-list GT (nuScenes, Waymo) into depth maps and the
checks of a GT map. They are defined in :mod:`dcpi.data.gt` (the datasets use them, and the data
layer does not import the evaluation); this module keeps their names here."""

from dcpi.data.gt import (  # noqa: F401 - re-exported
    MAX_PLAUSIBLE_MEDIAN_DEPTH,
    gt_problem,
    is_point_list,
    nonfinite_fraction,
    points_to_depth_map,
)
