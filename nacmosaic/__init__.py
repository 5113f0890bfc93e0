"""nacmosaic: register and mosaic LROC NAC frames taken under very different sun angles."""

__version__ = "0.1.0"
