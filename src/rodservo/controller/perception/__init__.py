"""Camera frame → rod mask → ordered SOM centerline with a validity verdict (paper III-B, V-A)."""
