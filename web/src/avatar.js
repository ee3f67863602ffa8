// A dropped .vrm avatar (@pixiv/three-vrm), driven by the stream's local bone rotations.
import * as THREE from "three";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";
import { VRMLoaderPlugin, VRMUtils } from "@pixiv/three-vrm";

export async function loadVrm(arrayBuffer) {
  const loader = new GLTFLoader();
  loader.register((parser) => new VRMLoaderPlugin(parser));
  const gltf = await loader.parseAsync(arrayBuffer, "");
  const vrm = gltf.userData.vrm;
  if (!vrm) throw new Error("not a VRM file (no VRM extension)");
  const vrm0 = vrm.meta && vrm.meta.metaVersion === "0";
  if (vrm0) VRMUtils.rotateVRM0(vrm); // VRM 0.x faces -z; the stream's rest pose faces +z like VRM 1.0
  vrm.scene.traverse((o) => { o.frustumCulled = false; });
  return new Avatar(vrm, vrm0);
}

export class Avatar {
  constructor(vrm, vrm0) {
    this.vrm = vrm;
    this.vrm0 = vrm0;
    const hips = vrm.humanoid.getNormalizedBoneNode("hips");
    vrm.scene.updateMatrixWorld(true);
    this.hipsHeight = hips ? hips.getWorldPosition(new THREE.Vector3()).y : 1;
    this.base = vrm.scene.position.clone();
  }

  // The bones it has among the stream's.
  bones(names) {
    return names.filter((n) => this.vrm.humanoid.getNormalizedBoneNode(n));
  }

  // hello: the stream's hello; frame: a pose (rotations (B, 4) x y z w, positions (J, 3)).
  apply(hello, frame, rootJoint, dt) {
    const rot = frame.rotations;
    for (let b = 0; b < hello.boneNames.length && 4 * b + 3 < rot.length; b++) {
      const node = this.vrm.humanoid.getNormalizedBoneNode(hello.boneNames[b]);
      if (!node) continue;
      const [x, y, z, w] = [rot[4 * b], rot[4 * b + 1], rot[4 * b + 2], rot[4 * b + 3]];
      if (this.vrm0) node.quaternion.set(-x, y, -z, w); // the pose turned half round about y, as the model is
      else node.quaternion.set(x, y, z, w);
    }
    if (hello.boneRest.length >= 3) {
      const s = this.hipsHeight / Math.max(1e-3, hello.boneRest[1]);
      const p = frame.positions;
      const r = 3 * rootJoint;
      this.vrm.scene.position.set(
        this.base.x + (p[r] - hello.boneRest[0]) * s,
        hello.floorY + (p[r + 1] - hello.floorY - hello.boneRest[1]) * s,
        this.base.z + (p[r + 2] - hello.boneRest[2]) * s,
      );
    }
    this.vrm.update(dt);
  }

  quaternion(name) {
    const node = this.vrm.humanoid.getNormalizedBoneNode(name);
    return node ? node.quaternion.toArray() : null;
  }
}
