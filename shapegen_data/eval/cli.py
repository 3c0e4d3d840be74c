from ..errors import NotAvailableError


def metrics_command(*a, **kw):
    raise NotAvailableError("shapegen metrics is not available in this version of shapegen yet")


def floor_command(*a, **kw):
    raise NotAvailableError("shapegen floor is not available in this version of shapegen yet")
