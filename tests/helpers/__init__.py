"""What several test modules share: constants, factories, real services (no fixtures)."""
