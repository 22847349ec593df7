"""The bag room: writing, scanning and repairing rosbag2/MCAP bags, and reading a run.

Pure Python (rosbags, mcap, NumPy; no rclpy).
"""

from eha_control.bag.errors import BagError
from eha_control.bag.scan import (BagInfo, McapScan, bag_info, bag_topics, find_mcap,
                                  open_messages, repair, scan_mcap)
from eha_control.bag.writer import DEFAULT_CHUNK_BYTES, BagWriter, contract_qos

__all__ = ['DEFAULT_CHUNK_BYTES', 'BagError', 'BagInfo', 'BagWriter', 'McapScan', 'bag_info',
           'bag_topics', 'contract_qos', 'find_mcap', 'open_messages', 'repair', 'scan_mcap']
