"""regctl: print-registration compensator design for rotogravure presses.

Data flows one way: ``plant`` (parameters) -> ``model`` (equations) ->
``simulate`` / ``linearize`` -> design -> closed-loop validation -> reports.
"""

__version__ = "0.1.0"
