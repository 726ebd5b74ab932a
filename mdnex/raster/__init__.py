"""BEV rasteriser: region rasters from the vector map and ego-centred crops from them."""

from mdnex.raster.codec import decode_bev, encode_bev, pack_layers, unpack_layers
from mdnex.raster.draw import lane_chevrons
from mdnex.raster.region import CROP_CENTER_PX, RegionRaster, build_region, unpack_words

__all__ = ["CROP_CENTER_PX", "RegionRaster", "build_region", "decode_bev", "encode_bev", "lane_chevrons",
           "pack_layers", "unpack_layers", "unpack_words"]
