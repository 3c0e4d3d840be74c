from ..errors import NotAvailableError


def verify_dataset(out, pixels=2000):
    raise NotAvailableError("shapegen verify is not available in this version of shapegen yet")
