"""Parameter studies composed from warp_softarm's solvers; no physics lives here."""
