"""Small geometry helpers shared by the tests (not a test module itself).

``tests/`` has no ``__init__.py``, so pytest puts it on ``sys.path`` and the
test files import this as ``from geometry_helpers import look_at``.
"""

from __future__ import annotations


from atlas.geometry.projection import look_at  # noqa: F401  (re-exported for the tests)


