"""Real-world rasters for ``companion evaluate --field``, from a package the project already depends on.

matplotlib ships two digital elevation models in its sample data (``matplotlib.cbook.get_sample_data``):

- ``jacksboro_fault_dem.npz``: elevation around the Jacksboro fault (Tennessee), 344 × 403 cells
  (matplotlib's shading examples);
- ``topobathy.npz``: topography and bathymetry, 91 × 120 cells (matplotlib's colormap-norm examples).

This script writes each as a 2-D ``.npy`` (``load_raster`` resamples a file to the mission grid by area
averaging and min-max normalises it). A third field, ``jacksboro_slope.npy``, is the slope magnitude of the
Jacksboro DEM (``|∇z|`` by central differences): a different kind of field (rough, many small ROI patches) from
the same survey, not an independent site.

Run: ``python benchmarks/real_rasters.py OUT_DIR``; prints one line per file.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from matplotlib import cbook


def main(out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with np.load(cbook.get_sample_data("jacksboro_fault_dem.npz", asfileobj=False)) as d:
        dem = np.asarray(d["elevation"], dtype=np.float64)
    with np.load(cbook.get_sample_data("topobathy.npz", asfileobj=False)) as d:
        topo = np.asarray(d["topo"], dtype=np.float64)
    gy, gx = np.gradient(dem)
    fields = {"jacksboro_dem": dem, "topobathy": topo, "jacksboro_slope": np.hypot(gx, gy)}
    for name, field in fields.items():
        path = out / f"{name}.npy"
        np.save(path, field)
        print(f"{path}: {field.shape[0]} × {field.shape[1]}, {field.min():.4g} … {field.max():.4g}")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python benchmarks/real_rasters.py OUT_DIR")
    main(Path(sys.argv[1]))
