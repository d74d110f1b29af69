"""4D sequences on disk: AMASS pose files, DFaust scan folders and registrations (`formats`)."""
