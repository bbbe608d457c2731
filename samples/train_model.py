"""Train a global PCA model and save it.

    python samples/train_model.py [SOURCE] [OUT.npz]

SOURCE defaults to ``synthetic:60`` (the project's generator); it may be an
ICT-FaceKit npz or folder, or a folder of registered meshes.
"""
import sys

import shapespace


def main(source="synthetic:60", out="model_pca.npz"):
    training = shapespace.load_training_set(source, samples=100, seed=0)
    model = shapespace.PCAModel(n_components=min(30, training.n_shapes - 1)).fit(training)
    shapespace.save_model(model, out)
    print(f"{model.n_params} components explain {100 * model.compactness()[model.n_params - 1]:.1f} % "
          f"of {training.n_shapes} faces -> {out}")


if __name__ == "__main__":
    main(*sys.argv[1:])
