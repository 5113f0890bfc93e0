"""Real LROC products as inputs: what a file is (from its label, not its extension) and how its
stored values become pixels.

- :mod:`~nacmosaic.products.product`: :class:`Product` and :func:`describe_product` (the dispatcher).
- :mod:`~nacmosaic.products.pds3`: PDS3 (ODL) label parser.
- :mod:`~nacmosaic.products.pds`: NAC EDR / CDR / RDR and other PDS3 images.
- :mod:`~nacmosaic.products.isis`: ISIS3 level-1 and level-2 cubes.
- :mod:`~nacmosaic.products.compand`: EDR decompanding.
- :mod:`~nacmosaic.products.pixels`: the pixel model and the one read path for frames.
"""

from nacmosaic.products.product import KINDS, Product, describe_product

__all__ = ["KINDS", "Product", "describe_product"]
