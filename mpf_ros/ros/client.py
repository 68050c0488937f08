"""Small helpers to drive the localizer from another process (tests, demo, tools)."""

from __future__ import annotations

import time

from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rcl_interfaces.srv import SetParameters

TRANSITIONS = {'configure': Transition.TRANSITION_CONFIGURE,
               'activate': Transition.TRANSITION_ACTIVATE,
               'deactivate': Transition.TRANSITION_DEACTIVATE,
               'cleanup': Transition.TRANSITION_CLEANUP}


class LifecycleClient:
    """Calls ``<node>/change_state``, ``<node>/get_state`` and ``<node>/set_parameters`` of a
    lifecycle node."""

    def __init__(self, node, target: str = 'mpf_localizer') -> None:
        self.node = node
        self._change = node.create_client(ChangeState, f'/{target}/change_state')
        self._get = node.create_client(GetState, f'/{target}/get_state')
        self._set = node.create_client(SetParameters, f'/{target}/set_parameters')

    def wait(self, timeout: float = 30.0) -> bool:
        """Wait until the node answers get_state (a request sent before the service is matched
        is lost, and a node that just exited can still look available, so poll)."""
        deadline = time.monotonic() + timeout
        if not (self._change.wait_for_service(timeout_sec=timeout) and
                self._get.wait_for_service(timeout_sec=timeout)):
            return False
        while time.monotonic() < deadline:
            try:
                self.state(timeout=1.0)
                return True
            except TimeoutError:
                continue
        return False

    def close(self) -> None:
        self.node.destroy_client(self._change)
        self.node.destroy_client(self._get)
        self.node.destroy_client(self._set)

    def _call(self, client, request, timeout: float):
        future = client.call_async(request)
        deadline = time.monotonic() + timeout
        while not future.done():
            if time.monotonic() > deadline:
                raise TimeoutError(f'no answer from {client.srv_name} in {timeout} s')
            time.sleep(0.01)
        return future.result()

    def change(self, transition: str, timeout: float = 60.0) -> bool:
        req = ChangeState.Request()
        req.transition.id = TRANSITIONS[transition]
        return bool(self._call(self._change, req, timeout).success)

    def change_label(self, label: str, timeout: float = 10.0) -> bool:
        req = ChangeState.Request()
        req.transition.label = label
        return bool(self._call(self._change, req, timeout).success)

    def state(self, timeout: float = 10.0) -> str:
        return self._call(self._get, GetState.Request(), timeout).current_state.label

    def set_parameter(self, name: str, value, timeout: float = 10.0) -> tuple[bool, str]:
        """Set one parameter; ``(successful, reason)`` as the node answered."""
        from rclpy.parameter import Parameter
        if not self._set.wait_for_service(timeout_sec=timeout):
            raise TimeoutError(f'{self._set.srv_name} is not available')
        req = SetParameters.Request()
        req.parameters = [Parameter(name, value=value).to_parameter_msg()]
        result = self._call(self._set, req, timeout).results[0]
        return bool(result.successful), str(result.reason)
