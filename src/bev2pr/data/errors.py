"""The one error type of bev2pr's data layer."""


class DatasetError(ValueError):
    """A dataroot, table, image or index that is not what bev2pr needs; the message says what is expected."""
