"""The CT wing: ingest, phantom, segment, surface, repair, qa."""
