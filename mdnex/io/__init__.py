"""Episode store: atomic writer, lazy reader, validation, MCAP export."""
