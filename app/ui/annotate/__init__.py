"""Annotate (T0 labels by clicking): `view` (AnnotateView: one browser's image, clicks, keys and Save), `edits` (the
label-state changes), `frame` (every view of a multiview frame labelled from clicks in a few), `markers` (the joint
markers above the image), `geometry` (where the image sits in the scene, click rays to pixels), `pointer_js` (the
browser script that keeps clicks and keys in order)."""

from app.ui.annotate.view import AnnotateView

__all__ = ["AnnotateView"]
