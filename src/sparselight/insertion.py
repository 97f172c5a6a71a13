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
fraction (Debevec's α R₁ + (1 − α)(I + R₁ − R₀) is the same expression). Renderings follow the
transport's model: Lambertian, and with a direct-light transport (K = 1) the objects neither
reflect light onto the scene nor receive light from it; with a transport of K > 1 bounces
(``build_transport(..., bounces=K)``) both are rendered with K, so the objects also reflect light
onto the scene and receive it from it.
"""

from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .scene import Scene
from .transport import build_transport, object_coverage

__all__ = ["Insertion", "insert_objects", "changed_pixels"]


@dataclass(frozen=True)
class Insertion:
    """The result of `insert_objects`; images (H, W) or (H, W, 3) float32 in the photo's units.

    Attributes
    ----------
    composite : the photo with the virtual objects and their shadows.
    alpha : (H, W) float64 in [0, 1], the virtual objects' coverage of each pixel.
    before, after : the scene rendered under the lighting without (R₀) and with (R₁) the objects.
    transport : Transport of the scene with the objects (reusable for more renderings).
    """

    composite: np.ndarray
    alpha: np.ndarray
    before: np.ndarray
    after: np.ndarray
    transport: object


def changed_pixels(photo, truth, rel=0.01):
    """(H, W) bool: where an image of the scene with the objects, ``truth``, differs from the
    ``photo`` without them by more than ``rel`` × the truth's maximum in some channel — the objects'
    own pixels and their shadows, the pixels an insertion is judged on."""
    diff = np.abs(np.asarray(truth, dtype=np.float64) - np.asarray(photo, dtype=np.float64))
    return (diff.max(axis=2) if diff.ndim == 3 else diff) > rel * float(np.max(truth))


def insert_objects(image, transport, lighting, objects, *, cache=True, progress=False, name="image"):
    """Render virtual objects into a photo of a known scene under recovered lighting.

    Parameters
    ----------
    image : (H, W) or (H, W, 3) array_like
        The photo, linear radiance, in the camera of ``transport.scene`` (the image the lighting
        was recovered from, or another one taken under the same light).
    transport : Transport
        Light transport of the real scene on every pixel that sees it (as `build_transport`
        makes it; not a `Transport.subset`), e.g. the one the lighting was recovered with.
    lighting : Lighting
        The recovered lighting, with as many channels as ``image`` (1 for (H, W), 3 for RGB).
    objects : sequence of SceneObject
        The virtual objects, in the scene's world coordinates.
    cache, progress
        As for `build_transport`, which ray traces the scene with the objects (same directions,
        sub-pixel samples and bounces as ``transport``).
    name : str, default="image"
        What error messages call the image (e.g. its file name).

    Returns
    -------
    Insertion
        ``composite`` = max(R₁ + (1 − α)(I − R₀), 0) (module docstring), and its parts.

    Raises
    ------
    InputError
        When there are no objects, the transport is a subset, the image does not match the
        camera or has NaN, infinite or negative values, or its channels differ from the lighting's.
    """
    objects = tuple(objects)
    if not objects:
        raise InputError("no virtual objects to insert")
    photo = np.asarray(image, dtype=np.float64)
    transport.from_image(photo, name)  # size and finiteness, with the error naming them
    if np.any(photo < 0):
        raise InputError(f"{name} has negative radiance values")
    if photo.ndim == 3 and photo.shape[2] == 1:
        photo = photo[..., 0]
    channels = 1 if photo.ndim == 2 else 3
    if lighting.channels != channels:
        raise InputError(f"the lighting has {lighting.channels} channel(s) and {name} {channels}: recover the lighting from this image's channels")
    scene = transport.scene
    seen = np.flatnonzero(object_coverage(scene, transport.spp).sum(axis=2).ravel() > 0)
    if not np.array_equal(seen, transport.pixel_index):
        raise InputError("the transport covers only some of the pixels that see the scene (a subset, e.g. of a masked photo): "
                         "pass the transport of the whole image")
    augmented = Scene(scene.objects + objects, scene.camera, name="+".join([scene.name] + [o.name for o in objects]))
    with_objects = build_transport(augmented, omega=transport.omega, spp=transport.spp, cache=cache, progress=progress,
                                   bounces=transport.bounces, bounce_settings=transport.bounce_settings)
    before = transport.to_image(lighting.render(transport)).astype(np.float64)
    after = with_objects.to_image(lighting.render(with_objects)).astype(np.float64)
    alpha = object_coverage(augmented, transport.spp)[..., len(scene.objects):].sum(axis=2)
    a = alpha if channels == 1 else alpha[..., None]
    composite = np.maximum(after + (1.0 - a) * (photo - before), 0.0)
    return Insertion(composite.astype(np.float32), alpha, before.astype(np.float32), after.astype(np.float32), with_objects)
