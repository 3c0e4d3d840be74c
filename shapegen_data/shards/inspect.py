from ..errors import NotAvailableError


def inspect_dataset(out, **kw):
    raise NotAvailableError("shapegen inspect is not available in this version of shapegen yet")
