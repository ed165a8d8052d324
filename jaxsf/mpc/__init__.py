"""The MPC: the OCP, its task errors, the interior-point SQP solver."""
