// The parts of three.js the viewer page uses, exposed as one global (window.THREE_GS):
// bundled by esbuild into an IIFE so the page can inline it and open from file://.
import * as THREE from 'three';
import { OrbitControls } from 'three/examples/jsm/controls/OrbitControls.js';
import { GLTFLoader } from 'three/examples/jsm/loaders/GLTFLoader.js';

window.THREE_GS = { THREE, OrbitControls, GLTFLoader };
