"""Developer tools (building the extension zips). Not shipped in the extension."""
