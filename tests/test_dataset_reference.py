"""Generated datasets are byte-identical to the reference: sha256 of every array of a tiny dataset of each preset
(recorded from main at 6490cd4, warp-lang and torch of requirements.lock, on CPU)."""

from __future__ import annotations

from dataset_reference import dataset_digests

REFERENCE = {
    "simb/7/train": {
        "pixels": "0e3724a514f526e95000039b65aeed6f0d5d3f833db490e0ec3e534020ac9a50",
        "boxes": "a9fa19b210416b635a8424df9d80a95814d205853d7eee885dbeaa31d29322e0",
        "position": "fd1e02a71c55f48108a4e6dbdbb06afe3972c6208c26a7fde563a5e820a892d9",
        "velocity": "21174cbf071329d166c65ac9d1e2eb2f38e9a5030fe41168e0e23aad7b156777",
        "ball_mask": "14efedb65f27351abca2bff8ed8a6964ac9f3f28df057e7202df4e3bfe631506",
        "env_mask": "1f981b61787cf33e2627ebeca39af8ebc6b64778ea82b7160ee1d1ceab1e7cbb",
        "borders": "72facbeadd9df0942be4d2409b0c4a096185265ee1101a8af899b0f8a7d6a6cf",
        "bar_center": "5ad206efd316d5371be307737c71a7e0bf41127bfc5a243ec13ac74eed66405c",
        "seed": "a6880ee6c97aac98a7cf5e59fca0459864dbd5aa7196c53f1644a73e2e608537",
        "scene_index": "cb342a04f91f5fecd8634e39018e27df6cbd69acf0281132e3decb7ddd965319"
    },
    "simb-border/3/test": {
        "pixels": "874df971d812d4ee39c004c4d6f6e9fd08064b326a8da0dbe3671f56c300f080",
        "boxes": "b66c5b47ef974ff51bca32941562c3ef194fc88683e0928802355be9e588e41a",
        "position": "98bc7666d2865000685a3a3ac073d73387ca21e828ea5cc1e803a19bb30ebbaf",
        "velocity": "b1b7e13290315724e93ae2829563c606eefbd2e2f910944c48812e77a4ef3cdd",
        "ball_mask": "4868ffba95909a11b765102001af59369ada2800fa665f882e638359322d3af9",
        "env_mask": "16a9e0ef8109394a77be478e2ce47686b917be7aa0463fc8c841f4567e2e5d37",
        "borders": "6722344fdd4b078b41d1f06b267d590f6f08c5f1fa76fc450c9ed84da85e2eb4",
        "bar_center": "5ad206efd316d5371be307737c71a7e0bf41127bfc5a243ec13ac74eed66405c",
        "seed": "6fb6d7d2cc8cf3eeed17b947b3ebfd8f2145837dbea3566cc337d3a9ae12227a",
        "scene_index": "cb342a04f91f5fecd8634e39018e27df6cbd69acf0281132e3decb7ddd965319"
    },
    "simb-split/11/val": {
        "pixels": "24f81fe4d9e5124149b39912375ec382b8c0f01d609f4e0d1ffb9a8faac8c99e",
        "boxes": "e3a2d9c803e1a4ba40737e0cfd3a57ff0dc42fc38c64ffb84d1b756c8e4f75ba",
        "position": "e44d8690a402f458cf1a7205fa35a14461e526b987127e48f30c6b362500c1c1",
        "velocity": "c1e85a580576f74fd51bad45d068fe3514986a0b4c401d705282472b69bf5c7b",
        "ball_mask": "226a08549a59235f4fe5efe7b77c2d644fd560207ade321402c96d0ccb0728f9",
        "env_mask": "084e594f796c2701c424108f3c8580164048fa87c95b48d2ef00663cfcdaa423",
        "borders": "022960b7877031c6716ad27ecb92c69eaf307c5a5b1be4744255d48e2a01e0bd",
        "bar_center": "b8bab2a36d88ff0c61c61d5e362e1ecc7d089ad1c48c7f55973cf1eb87ed6c0f",
        "seed": "2a5caccd4bd16a57114ba1b9b136bce09abbbc1c751aa33477f6a4463d1d8d6a",
        "scene_index": "cb342a04f91f5fecd8634e39018e27df6cbd69acf0281132e3decb7ddd965319"
    }
}
"""`python tests/dataset_reference.py` at 6490cd4, before the dataset code moved into one package."""


def test_generated_datasets_are_byte_identical_to_the_reference(tmp_path):
    assert dataset_digests(str(tmp_path)) == REFERENCE
