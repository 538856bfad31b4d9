"""The storage core: the dataset (read side), the writer, commits and verification."""
