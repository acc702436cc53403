"""The live local viewer (``starship-mj serve``, SPEC section 5, ``docs/viewer.md``).

:mod:`~starship_mj.viewer.session` validates requests and runs the solves and flights (the same
library calls as the command line); :mod:`~starship_mj.viewer.server` is the HTTP layer (standard
library); ``static/`` holds the page (HTML, CSS and JavaScript, no external code).
"""
