from ..errors import NotAvailableError


def train_estimator_command(*a, **kw):
    raise NotAvailableError("shapegen train estimator is not available in this version yet")


def train_sdfnet_command(*a, **kw):
    raise NotAvailableError("shapegen train sdfnet is not available in this version yet")


def eval_command(*a, **kw):
    raise NotAvailableError("shapegen eval is not available in this version of shapegen yet")
