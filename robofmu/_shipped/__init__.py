"""The shipped folders (FMU sources, scenarios, benchmark source) as packages; see robofmu.locations."""
