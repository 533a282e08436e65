"""Other tools as engines: the scenario exported as SSP and run in fmpy.ssp (:mod:`.ssp`), in libcosim (:mod:`.libcosim`) and in ecos (:mod:`.ecos`)."""
