"""Motion sequences, Recordings (the stable capture input format), windows and shards."""
