"""BEV rasteriser: region rasters from the vector map and ego-centred crops from them."""

from mdnex.raster.draw import lane_chevrons
from mdnex.raster.region import CROP_CENTER_PX, RegionRaster, build_region, unpack_words

__all__ = ["CROP_CENTER_PX", "RegionRaster", "build_region", "lane_chevrons", "unpack_words"]
