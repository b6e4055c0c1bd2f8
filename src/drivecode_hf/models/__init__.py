"""Model folders. Each holds exactly the files that travel inside a saved checkpoint (remote code)."""
