"""Recordings: the one MCAP writer, the one reader, recovery of torn files, the recorder process."""
