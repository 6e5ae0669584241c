"""The pipeline process and its MCAP recorder: subscribe to the acquisition, log everything,
run the streaming stages."""
