"""The live operator view (``--view``): a web page, served by the server process, that shows what
the system sees and answers while it runs (the latest frame with its face boxes, the dialogue with
each turn's probabilities, live figures), pushed to the browser by Server-Sent Events. The same
page labels human turns (labelling.py) and reviews a recorded session (review.py: ``ugotme review``)."""

from .access import DEFAULT_VIEW_PORT, ViewOptions, view_token
from .view import OperatorView

__all__ = ["OperatorView", "ViewOptions", "view_token", "DEFAULT_VIEW_PORT"]
