"""BEV rasteriser: region rasters from the vector map and ego-centred crops from them."""

from mdnex.raster.codec import decode_bev, encode_bev

__all__ = ["decode_bev", "encode_bev"]
