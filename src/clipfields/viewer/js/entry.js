// The subset of three.js (MIT, https://threejs.org) the viewer uses, bundled into
// ../static/three.bundle.min.js by build.sh (esbuild, tree-shaken, minified).
export {
  AxesHelper,
  Box3,
  BufferAttribute,
  BufferGeometry,
  Color,
  ConeGeometry,
  Float32BufferAttribute,
  Group,
  Line,
  LinearSRGBColorSpace,
  LineBasicMaterial,
  Mesh,
  MeshBasicMaterial,
  PerspectiveCamera,
  Points,
  PointsMaterial,
  Scene,
  SphereGeometry,
  Vector3,
  WebGLRenderer,
} from "three";
export { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";
