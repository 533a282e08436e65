"""Other tools as engines: the scenario exported as SSP (:mod:`.ssp`) and run in libcosim (:mod:`.libcosim`)."""
