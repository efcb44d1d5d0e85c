"""CANopen CiA 402 cyclic-synchronous-position drives on python-can (driver ``can402``)."""
