"""The phone control page: an HTTP server inside the agent (FastAPI + uvicorn) over the command layer."""
