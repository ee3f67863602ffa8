// Builds the viewer into the Python package (stream/web/dist), which `choreograph serve` serves at GET /.
import { defineConfig } from "vite";

export default defineConfig({
  base: "./",
  build: {
    outDir: "../stream/web/dist",
    emptyOutDir: true,
    chunkSizeWarningLimit: 2000,
    assetsInlineLimit: 0,
  },
});
