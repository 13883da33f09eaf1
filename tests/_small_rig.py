"""The built-in rig shortened to fewer links, so that the full chain is cheap in a test."""

from jaxchain.rig import DEFAULT_RIG_PATH

LINKS = 180


def small_rig(path, links: int = LINKS):
    """Write the built-in rig with ``links`` links to ``path``, its four straights shortened so that the layout
    closes; returns ``path``."""
    text = DEFAULT_RIG_PATH.read_text(encoding="utf-8")
    straight = (links * 0.0335 - 2 * 1.5708 - 2 * 0.2033) / 4
    text = text.replace("links = 540", f"links = {links}").replace("length_m = 3.6354", f"length_m = {straight:.6f}")
    path.write_text(text, encoding="utf-8")
    return path
