"""FMU sources, one model per module (robofmu build); this file makes the folder the package robofmu._shipped.plant."""
