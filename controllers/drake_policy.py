"""The trained policy as a Drake controller system (input "state", output "thrust").

The network runs in C++ through ``pydrake.systems.primitives.MultilayerPerceptron``
(double, AutoDiffXd and Expression), with the normalisation and the hover pin folded
into its first and last layers, followed by a ``Saturation`` to the thrust bounds.
"""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.primitives import MultilayerPerceptron, PerceptronActivationType, Saturation

from controllers.policy import PolicyNetwork


class NeuralPolicyController(Diagram):
    """Diagram: input port "state" (6) -> output port "thrust" (n_u, N), saturated.

    Drake has no public setter for a LeafSystem's default numeric parameters, so the
    trained weights are written into a context by :meth:`set_weights`; a context made
    by ``CreateDefaultContext`` of this diagram already has them, and for a parent
    diagram call ``controller.set_weights(parent_context)``.
    """

    def __init__(self, policy: PolicyNetwork, saturate: bool = True):
        Diagram.__init__(self)
        layers = policy.affine_layers()
        sizes = [layers[0][0].shape[1]] + [W.shape[0] for W, _ in layers]
        activations = [PerceptronActivationType.kTanh] * (len(layers) - 1) + [PerceptronActivationType.kIdentity]
        builder = DiagramBuilder()
        self.mlp = builder.AddNamedSystem("mlp", MultilayerPerceptron(sizes, activations))
        params = np.zeros(self.mlp.num_parameters())
        for i, (W, b) in enumerate(layers):
            self.mlp.SetWeights(params, i, W)
            self.mlp.SetBiases(params, i, b)
        self.weights = params
        spec = policy.spec
        self.spec = spec
        builder.ExportInput(self.mlp.get_input_port(), "state")
        if saturate:
            sat = builder.AddNamedSystem("saturation", Saturation(spec.control_lower, spec.control_upper))
            builder.Connect(self.mlp.get_output_port(), sat.get_input_port())
            builder.ExportOutput(sat.get_output_port(), "thrust")
        else:
            builder.ExportOutput(self.mlp.get_output_port(), "thrust")
        builder.BuildInto(self)
        self.set_name("neural_policy")

    def set_weights(self, root_context) -> None:
        """Loads the trained weights into ``root_context`` (of this or a parent diagram)."""
        self.mlp.SetParameters(self.mlp.GetMyMutableContextFromRoot(root_context), self.weights)

    def CreateDefaultContext(self):  # noqa: N802 (Drake naming)
        context = Diagram.CreateDefaultContext(self)
        self.set_weights(context)
        return context


def make_policy_controller(policy: PolicyNetwork, saturate: bool = True) -> NeuralPolicyController:
    """The policy as a Drake system; see :class:`NeuralPolicyController`."""
    return NeuralPolicyController(policy, saturate=saturate)
