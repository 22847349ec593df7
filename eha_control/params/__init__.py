"""The parameter room: schema, node-local parameters, params files, config builders.

Pure Python (no rclpy).  The names most callers need are re-exported here.
"""

from eha_control.params.configs import controller_config, model_from, reference_from
from eha_control.params.files import config_path, load_params, parse_override
from eha_control.params.schema import (NODES, SCHEMA, ParamError, Spec, check, defaults,
                                       node_local_spec)

__all__ = ['NODES', 'SCHEMA', 'ParamError', 'Spec', 'check', 'config_path', 'controller_config',
           'defaults', 'load_params', 'model_from', 'node_local_spec', 'parse_override',
           'reference_from']
