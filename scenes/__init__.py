"""Scene builders: each module turns drlab objects (meshes, face models, cameras, lights) into a
differentiable renderer (`drlab.framework.render`) for one kind of experiment."""
