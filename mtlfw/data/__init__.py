"""Data sets (synthetic world, Argoverse 2), transforms, collate and the DataModule."""
