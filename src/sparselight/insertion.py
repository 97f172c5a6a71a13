"""Virtual objects in a photo, lit and shadowed by the recovered lighting (augmented reality).

The use Mei et al. (TIP 2011, Sec. 1) give for illumination recovery: "virtual objects are
inserted and seamlessly integrated into a real scene" and cast shadows on it. With the lighting
recovered from the photo I of a scene whose geometry is known, the scene is rendered twice under
that lighting: R₀ as it is and R₁ with the virtual objects added (their own shading, and their
shadows on the real surfaces). Differential rendering (Debevec, "Rendering synthetic objects into
real scenes", SIGGRAPH 1998) keeps everything of the photo that the model does not explain and adds
only the change the objects make:

    composite = max(R₁ + (1 − α)(I − R₀), 0),

α the objects' coverage of each pixel (`sparselight.transport.object_coverage`). Where no object
is seen (α = 0) this is the photo plus the change, I + R₁ − R₀: darker where the objects cast
shadows. Where an object covers the pixel (α = 1) it is the object's rendering R₁. On an object's
edge R₁ already mixes the object and the scene behind it as the pixel's sub-samples see them,
and the photo's residual I − R₀, what the model does not explain, is kept for the uncovered
fraction (Debevec's α R₁ + (1 − α)(I + R₁ − R₀) is the same expression). R₀ and R₁ are images
of the lighting (`sparselight.render.render_lighting`, DESIGN.md §9), with the same sub-pixel
samples and sky rays, so that they agree exactly wherever the objects change nothing. Renderings
are Lambertian. With ``bounces=1`` (direct light only, the paper's model) the objects neither
reflect light onto the scene nor receive light from it: they only shadow it. With K > 1 both
renderings carry up to K − 1 diffuse interreflections, so an object also brightens the surfaces
next to it and is lit by them; R₀ and R₁ then trace their interreflections on different surface
caches, so R₁ − R₀ also holds the difference of two frozen noise patterns of the indirect light
(module docstring of `sparselight.transport._bounce`), small against the light the objects add.
"""

from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .render import DEFAULT_QUALITY, QUALITY, render_lighting
from .scene import Scene
from .transport import object_coverage

__all__ = ["Insertion", "insert_objects", "changed_pixels"]


@dataclass(frozen=True)
class Insertion:
    """The result of `insert_objects`; images (H, W) or (H, W, 3) float32 in the photo's units.

    Attributes
    ----------
    composite : the photo with the virtual objects and their shadows.
    alpha : (H, W) float64 in [0, 1], the virtual objects' coverage of each pixel.
    before, after : the scene rendered under the lighting without (R₀) and with (R₁) the objects.
    """

    composite: np.ndarray
    alpha: np.ndarray
    before: np.ndarray
    after: np.ndarray


def changed_pixels(photo, truth, rel=0.01):
    """(H, W) bool: where an image of the scene with the objects, ``truth``, differs from the
    ``photo`` without them by more than ``rel`` × the truth's maximum in some channel — the objects'
    own pixels and their shadows, the pixels an insertion is judged on."""
    diff = np.abs(np.asarray(truth, dtype=np.float64) - np.asarray(photo, dtype=np.float64))
    return (diff.max(axis=2) if diff.ndim == 3 else diff) > rel * float(np.max(truth))


def insert_objects(
    image, scene, lighting, objects, *, quality=DEFAULT_QUALITY, seed=0, bounces=1, progress=False, name="image"
):
    """Render virtual objects into a photo of a known scene under recovered lighting.

    Parameters
    ----------
    image : (H, W) or (H, W, 3) array_like
        The photo, linear radiance, in the camera of ``scene`` (the image the lighting was
        recovered from, or another one taken under the same light).
    scene : Scene
        The real scene, in the photo's camera.
    lighting : Lighting
        The recovered lighting, with as many channels as ``image`` (1 for (H, W), 3 for RGB).
    objects : sequence of SceneObject
        The virtual objects, in the scene's world coordinates.
    quality, seed, bounces, progress
        Of the two renderings, as for `sparselight.render.render_lighting`; ``bounces`` K > 1 lets the
        objects reflect light onto the scene and receive it.
    name : str, default="image"
        What error messages call the image (e.g. its file name).

    Returns
    -------
    Insertion
        ``composite`` = max(R₁ + (1 − α)(I − R₀), 0) (module docstring), and its parts.

    Raises
    ------
    InputError
        When there are no objects, the image does not match the camera or has NaN, infinite or
        negative values, or its channels differ from the lighting's.
    """
    objects = tuple(objects)
    if not objects:
        raise InputError("no virtual objects to insert")
    photo = np.asarray(image, dtype=np.float64)
    h, w = scene.camera.height, scene.camera.width
    if photo.ndim not in (2, 3) or photo.shape[:2] != (h, w) or (photo.ndim == 3 and photo.shape[2] not in (1, 3)):
        raise InputError(
            f"{name} must have shape ({h}, {w}) or ({h}, {w}, 3) to match the scene's camera; got {photo.shape}"
        )
    if not np.all(np.isfinite(photo)):
        raise InputError(f"{name} has NaN or infinite values")
    if np.any(photo < 0):
        raise InputError(f"{name} has negative radiance values")
    if photo.ndim == 3 and photo.shape[2] == 1:
        photo = photo[..., 0]
    channels = 1 if photo.ndim == 2 else 3
    if lighting.channels != channels:
        raise InputError(
            f"the lighting has {lighting.channels} channel(s) and {name} {channels}: recover the lighting from this "
            "image's channels"
        )
    augmented = Scene(scene.objects + objects, scene.camera, name="+".join([scene.name] + [o.name for o in objects]))
    kwargs = {"quality": quality, "seed": seed, "bounces": bounces, "progress": progress}
    before = render_lighting(scene, lighting, **kwargs).astype(np.float64)
    after = render_lighting(augmented, lighting, **kwargs).astype(np.float64)
    alpha = object_coverage(augmented, QUALITY[quality]["spp"])[..., len(scene.objects) :].sum(axis=2)
    a = alpha if channels == 1 else alpha[..., None]
    composite = np.maximum(after + (1.0 - a) * (photo - before), 0.0)
    return Insertion(composite.astype(np.float32), alpha, before.astype(np.float32), after.astype(np.float32))
