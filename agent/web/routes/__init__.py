"""The phone page's HTTP routes, one ``APIRouter`` per area; ``agent.web.server.build_app`` includes them.

Every route reaches the ``WebServer`` through the ``Web`` dependency (``request.app.state.web``) and
calls the one command layer (``agent.commands``) with its pydantic models as request bodies.
"""

from agent.web.routes import cameras, events, motion, pages, runs, status

ROUTERS = [pages.router, status.router, runs.router, cameras.router, motion.router, events.router]

__all__ = ["ROUTERS"]
