"""BDD-X converter: the annotation CSV, split files, BDD100K videos and info files -> MD-NEX episodes."""
