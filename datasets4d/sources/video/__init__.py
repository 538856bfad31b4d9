"""Video files (mp4, mkv, ...) decoded with PyAV."""
