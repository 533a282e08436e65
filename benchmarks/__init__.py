"""The benchmark FMU's source (robofmu bench); this file makes the folder the package robofmu._shipped.benchmarks."""
