"""Click command groups. No logic here: parsing, output and exit codes only."""
