// Runs Assimp's SplitByBoneCount on one file and prints what it produced as JSON.
//
// usage: split_by_bones FILE LIMIT [--dump OUT.json]
//
// Three imports of FILE: a baseline without the split (Triangulate |
// LimitBoneWeights | JoinIdenticalVertices) for the "before" numbers, then the
// same flags plus SplitByBoneCount with AI_CONFIG_PP_SBBC_MAX_BONES = LIMIT
// ("vertices_after": in ReadFile the split runs before JoinIdenticalVertices,
// which re-welds each submesh); a third import applies SplitByBoneCount alone
// to the welded baseline, as its own post-processing step: its time
// (split_step_seconds; -1 if that failed) and its output, which is not re-welded
// ("split_step_vertices_after": the step copies every face corner of a split
// mesh into a vertex of its own).
// --dump writes the baseline meshes (triangles and per-vertex weights) so that
// vblend can partition exactly the data Assimp saw.
#include <assimp/Importer.hpp>
#include <assimp/config.h>
#include <assimp/postprocess.h>
#include <assimp/scene.h>

#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <string>
#include <vector>

namespace {

constexpr unsigned kBaseFlags = aiProcess_Triangulate | aiProcess_LimitBoneWeights | aiProcess_JoinIdenticalVertices;

double seconds_since(std::chrono::steady_clock::time_point start) {
    return std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
}

// Bones of a mesh with at least one non-zero weight: Assimp keeps empty bones.
unsigned used_bones(const aiMesh* mesh) {
    unsigned used = 0;
    for (unsigned b = 0; b < mesh->mNumBones; ++b) {
        const aiBone* bone = mesh->mBones[b];
        for (unsigned w = 0; w < bone->mNumWeights; ++w) {
            if (bone->mWeights[w].mWeight != 0.0f) {
                ++used;
                break;
            }
        }
    }
    return used;
}

void print_mesh_list(const aiScene* scene, const char* key) {
    std::printf("  \"%s\": [", key);
    for (unsigned m = 0; m < scene->mNumMeshes; ++m) {
        const aiMesh* mesh = scene->mMeshes[m];
        std::printf("%s\n    {\"name\": \"%s\", \"vertices\": %u, \"faces\": %u, \"bones\": %u, \"used_bones\": %u}",
                    m ? "," : "", mesh->mName.C_Str(), mesh->mNumVertices, mesh->mNumFaces, mesh->mNumBones,
                    used_bones(mesh));
    }
    std::printf("\n  ]");
}

unsigned total_vertices(const aiScene* scene) {
    unsigned total = 0;
    for (unsigned m = 0; m < scene->mNumMeshes; ++m) total += scene->mMeshes[m]->mNumVertices;
    return total;
}

bool dump_meshes(const aiScene* scene, const char* path) {
    FILE* out = std::fopen(path, "w");
    if (!out) return false;
    std::fprintf(out, "{\"meshes\": [");
    for (unsigned m = 0; m < scene->mNumMeshes; ++m) {
        const aiMesh* mesh = scene->mMeshes[m];
        std::fprintf(out, "%s\n{\"name\": \"%s\", \"vertex_count\": %u, \"bone_count\": %u,\n \"face_sizes\": [", m ? "," : "",
                     mesh->mName.C_Str(), mesh->mNumVertices, mesh->mNumBones);
        for (unsigned f = 0; f < mesh->mNumFaces; ++f) std::fprintf(out, "%s%u", f ? "," : "", mesh->mFaces[f].mNumIndices);
        std::fprintf(out, "],\n \"corner_verts\": [");
        bool first = true;
        for (unsigned f = 0; f < mesh->mNumFaces; ++f) {
            for (unsigned i = 0; i < mesh->mFaces[f].mNumIndices; ++i) {
                std::fprintf(out, "%s%u", first ? "" : ",", mesh->mFaces[f].mIndices[i]);
                first = false;
            }
        }
        // Weights as (vertex, bone, weight) triples.
        std::fprintf(out, "],\n \"weights\": [");
        first = true;
        for (unsigned b = 0; b < mesh->mNumBones; ++b) {
            const aiBone* bone = mesh->mBones[b];
            for (unsigned w = 0; w < bone->mNumWeights; ++w) {
                std::fprintf(out, "%s[%u,%u,%.9g]", first ? "" : ",", bone->mWeights[w].mVertexId, b,
                             bone->mWeights[w].mWeight);
                first = false;
            }
        }
        std::fprintf(out, "]}");
    }
    std::fprintf(out, "\n]}\n");
    return std::fclose(out) == 0;
}

}  // namespace

int main(int argc, char** argv) {
    if (argc != 3 && !(argc == 5 && std::strcmp(argv[3], "--dump") == 0)) {
        std::fprintf(stderr, "usage: %s FILE LIMIT [--dump OUT.json]\n", argv[0]);
        return 2;
    }
    const char* path = argv[1];
    const int limit = std::atoi(argv[2]);

    Assimp::Importer baseline;
    auto start = std::chrono::steady_clock::now();
    const aiScene* before = baseline.ReadFile(path, kBaseFlags);
    const double baseline_seconds = seconds_since(start);
    if (!before) {
        std::fprintf(stderr, "assimp: %s\n", baseline.GetErrorString());
        return 1;
    }
    if (argc == 5 && !dump_meshes(before, argv[4])) {
        std::fprintf(stderr, "cannot write %s\n", argv[4]);
        return 1;
    }

    Assimp::Importer importer;
    importer.SetPropertyInteger(AI_CONFIG_PP_SBBC_MAX_BONES, limit);
    start = std::chrono::steady_clock::now();
    const aiScene* after = importer.ReadFile(path, kBaseFlags | aiProcess_SplitByBoneCount);
    const double split_seconds = seconds_since(start);
    if (!after) {
        std::fprintf(stderr, "assimp: %s\n", importer.GetErrorString());
        return 1;
    }

    // The split alone: a third import without it, then SplitByBoneCount as its
    // own post-processing step. Its output is not re-joined (in ReadFile the
    // split runs before JoinIdenticalVertices), so only its time is used.
    Assimp::Importer stepwise;
    stepwise.SetPropertyInteger(AI_CONFIG_PP_SBBC_MAX_BONES, limit);
    double split_step_seconds = -1.0;
    long split_step_vertices_after = -1;
    if (stepwise.ReadFile(path, kBaseFlags)) {
        start = std::chrono::steady_clock::now();
        const aiScene* split = stepwise.ApplyPostProcessing(aiProcess_SplitByBoneCount);
        if (split) {
            split_step_seconds = seconds_since(start);
            split_step_vertices_after = total_vertices(split);
        }
    }

    std::printf("{\n  \"file\": \"%s\",\n  \"limit\": %d,\n", path, limit);
    std::printf("  \"meshes_before\": %u,\n  \"vertices_before\": %u,\n", before->mNumMeshes, total_vertices(before));
    std::printf("  \"submeshes\": %u,\n  \"vertices_after\": %u,\n", after->mNumMeshes, total_vertices(after));
    std::printf("  \"baseline_seconds\": %.6f,\n  \"split_seconds\": %.6f,\n", baseline_seconds, split_seconds);
    std::printf("  \"split_step_seconds\": %.9f,\n", split_step_seconds);
    std::printf("  \"split_step_vertices_after\": %ld,\n", split_step_vertices_after);
    print_mesh_list(before, "before");
    std::printf(",\n");
    print_mesh_list(after, "after");
    std::printf("\n}\n");
    return 0;
}
