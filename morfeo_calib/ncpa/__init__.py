"""NCPA look-up tables and truth-sensing modal offsets."""
