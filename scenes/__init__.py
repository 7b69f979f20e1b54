"""Scene builders: each module turns drlab objects (meshes, face models, cameras, lights) into a
differentiable renderer (`framework.bridge`) for one kind of experiment."""
