"""synth: procedural and real lunar DEMs, illumination rendering, and pair datasets with ground truth.

Modules by stage: DEMs -- ``dem_config`` (parameters, presets), ``relief`` (fractal relief,
massifs), ``craters`` (morphology, population), ``dem`` (the generator), ``dem_io`` (real DEM
files), ``dem_source`` (file, spec or Dem); rendering -- ``render`` (ortho), ``shadows`` (cast shadows, solar disk), ``camera``,
``raycast``, ``perspective``, ``view_mapping``; pair datasets -- ``pairs`` (ortho),
``persp_pairs`` (perspective), ``ground_truth``, ``dataset_manifest`` (format),
``dataset_writer`` (resumable writing), ``array_files`` (PNG / .npy), ``dataset`` (loading);
figures and samples -- ``figures``, ``nac_samples``.

Depends on third-party numerics and raster packages (numpy, scipy, OpenCV, rasterio, pyproj) and
the foundation ``nacbase`` only; never imports the application or ``training``.
"""
