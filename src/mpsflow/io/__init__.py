"""Output shared by every method: VTU/PVD frames, CSV probes, JSON summary, pictures."""
