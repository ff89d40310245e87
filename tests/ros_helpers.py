"""Helpers the ROS tests share."""
from __future__ import annotations

import time


def wait(pred, timeout: float = 30.0) -> bool:
    """Poll ``pred`` every 50 ms until it is true (True) or ``timeout`` seconds pass (False)."""
    end = time.time() + timeout
    while time.time() < end:
        if pred():
            return True
        time.sleep(0.05)
    return False
