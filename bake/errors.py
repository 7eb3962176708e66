"""The bake's user-fixable error: bad settings or input the bake cannot use.

A subclass of core.errors.PRTError, the one root every entry point catches; the
world, geometry, storage and part errors are PRTErrors of their own, so the bake
lets them through as they are instead of wrapping them."""
from ..core.errors import PRTError


class BakeInputError(PRTError):
    """Bad input the user can fix; nothing has been changed."""
