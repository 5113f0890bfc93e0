"""synth: procedural and real lunar DEMs, illumination rendering, and pair datasets with ground truth.

Depends on numpy, scipy and rasterio only; never imports ``training``.
"""
