"""bridgeid replay: read MCAP logs, republish or feed them to the pipeline."""
