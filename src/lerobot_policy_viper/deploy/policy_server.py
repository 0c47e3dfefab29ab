"""LeRobot's asynchronous policy server, able to serve Viper.

    viper-policy-server --host=127.0.0.1 --port=8080 --fps=30
    python -m lerobot.async_inference.robot_client --policy_type=viper \\
        --pretrained_name_or_path=<checkpoint> --actions_per_chunk=20 --robot.type=... \\
        --server_address=127.0.0.1:8080 --fps=30

The flags are LeRobot's own (`PolicyServerConfig`, `RobotClientConfig`). LeRobot 0.6.1's server
(`lerobot.async_inference.policy_server`) refuses policy types outside its
`SUPPORTED_POLICIES` and never imports plugins; this server registers "viper" there
(`compat_lerobot.register_async_policy`, version-gated) and subclasses LeRobot's `PolicyServer`.

Histories under sparse observations. The robot client sends an observation only when its
action queue runs low, stamped with the timestep of the last action it executed, and the server
runs inference only on some of those. Viper's histories read fixed step offsets (t-49..t for the
joints, t-40, .., t for the camera), so this server places every observation it receives in
Viper's histories at its timestep (`ViperPolicy.observe(batch, step)`), and plans at the
timestep of the observation it runs inference on. A step the client did not send holds the
latest observation before it (zero-order hold, `StepHistory`). With a client that sends every
step (`--chunk_size_threshold=1.0`) nothing is held and the plans equal the synchronous loop's.
Other policy types are served exactly as LeRobot's server serves them.

Failure monitor (off by default): `--failure_monitor=<failure_monitor_<task>.json>` (a combination
fitted by `viper-stability failure`) attaches `stability.failure_monitor.FailureMonitor` to the
served Viper policy; it logs one warning line when it raises its alarm, and `failure_alarm` is the
flag a caller of this server object reads (reset with the policy when a client connects).
"""

import logging
import threading
from concurrent import futures
from dataclasses import asdict, dataclass, field
from pprint import pformat

import draccus

from .. import compat_lerobot
from ..modeling_viper import ViperPolicy

compat_lerobot.register_async_policy()

import grpc  # noqa: E402
from lerobot.async_inference.configs import PolicyServerConfig  # noqa: E402
from lerobot.async_inference.helpers import TimedObservation, raw_observation_to_observation  # noqa: E402
from lerobot.async_inference.policy_server import PolicyServer  # noqa: E402
from lerobot.transport import services_pb2_grpc  # noqa: E402


@dataclass
class ViperPolicyServerConfig(PolicyServerConfig):
    """LeRobot's server flags, and Viper's failure monitor."""

    failure_monitor: str | None = field(
        default=None, metadata={"help": "a fitted failure monitor (failure_monitor_<task>.json); off when unset"})


class ViperPolicyServer(PolicyServer):
    """LeRobot's `PolicyServer` that keeps Viper's histories by the observations' timesteps."""

    def __init__(self, config: PolicyServerConfig):
        super().__init__(config)
        self._policy_lock = threading.Lock()  # observations and plans come from different gRPC threads
        self._plan_step: int | None = None
        self.observations_placed = 0  # since the last client connected

    @property
    def serves_viper(self) -> bool:
        return isinstance(self.policy, ViperPolicy)

    def _reset_server(self) -> None:
        super()._reset_server()
        self.observations_placed = 0
        if self.serves_viper:
            with self._policy_lock:
                self.policy.reset()

    def SendPolicyInstructions(self, request, context):  # noqa: N802  (LeRobot's gRPC method name)
        reply = super().SendPolicyInstructions(request, context)
        path = getattr(self.config, "failure_monitor", None)
        if path and self.serves_viper:
            from ..stability.failure_monitor import attach

            attach(self.policy, self.preprocessor, path)
            self.logger.info(f"Viper failure monitor on ({path})")
        return reply

    @property
    def failure_alarm(self) -> bool:
        """Whether the failure monitor has raised its alarm since the client connected (False when off)."""
        monitor = getattr(self.policy, "monitor", None)
        alarm = getattr(monitor, "alarm", False) if monitor is not None else False
        return bool(alarm is not False and alarm.any()) if hasattr(alarm, "any") else bool(alarm)

    def _enqueue_observation(self, obs: TimedObservation) -> bool:
        if self.serves_viper:
            self._observe(obs)
        return super()._enqueue_observation(obs)

    def _observe(self, obs: TimedObservation) -> None:
        batch = self.preprocessor(raw_observation_to_observation(
            obs.get_observation(), self.lerobot_features, self.policy_image_features))
        with self._policy_lock:
            try:
                self.policy.observe(batch, step=obs.get_timestep())
                self.observations_placed += 1
            except ValueError as e:  # an observation older than one already placed
                self.logger.warning(f"Observation #{obs.get_timestep()} not placed in Viper's histories: {e}")

    def _predict_action_chunk(self, observation_t: TimedObservation):
        self._plan_step = observation_t.get_timestep()
        return super()._predict_action_chunk(observation_t)

    def _get_action_chunk(self, observation: dict):
        if not self.serves_viper:
            return super()._get_action_chunk(observation)
        with self._policy_lock:  # the observation itself is already in the histories (_enqueue_observation)
            chunk = self.policy.plan(step=self._plan_step)["action"]
        return chunk[:, : self.actions_per_chunk, :]


def start(config: PolicyServerConfig, max_workers: int = 4) -> tuple[ViperPolicyServer, grpc.Server]:
    """Start a `ViperPolicyServer` on config.host:config.port; returns (servicer, gRPC server)."""
    policy_server = ViperPolicyServer(config)
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=max_workers))
    services_pb2_grpc.add_AsyncInferenceServicer_to_server(policy_server, server)
    server.add_insecure_port(f"{config.host}:{config.port}")
    server.start()
    policy_server.logger.info(f"ViperPolicyServer started on {config.host}:{config.port}")
    return policy_server, server


@draccus.wrap()
def serve(cfg: ViperPolicyServerConfig) -> None:
    """`viper-policy-server`: LeRobot's policy server command line, serving Viper too."""
    logging.info(pformat(asdict(cfg)))
    _, server = start(cfg)
    server.wait_for_termination()


def main() -> None:
    serve()


if __name__ == "__main__":
    main()
