"""The HTTP job API of mslnet (FastAPI). It never imports torch: jobs go to ``worker`` by name."""
