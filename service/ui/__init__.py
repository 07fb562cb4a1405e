"""Browser pages of the service: the job list and a live job page (``/ui/jobs``).

Include :data:`router` in the app; templates and static files are package data.
"""

from service.ui._pages import router

__all__ = ["router"]
